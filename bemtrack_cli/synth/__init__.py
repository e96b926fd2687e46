"""Synthetic test data, outside the numerical core: an independent plane-stress FEM (scikit-fem,
the ``synth`` extra) for ground truth, rendered image sequences with truth fiducials, contours and
loads (:mod:`.sequences`), and cluttered classifier scenes (:mod:`.scenes`)."""
