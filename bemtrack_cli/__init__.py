"""bemtrack: boundary-element deformable object tracking (after Greminger & Nelson, IJCV 2008)."""

__version__ = "0.1.0"
