"""The background writer: order, completeness, bounded queue, errors surfacing in the main thread."""

import threading
import time

import pytest

from bemtrack_cli.background import BackgroundWriter, InlineWriter
from bemtrack_cli.errors import BemtrackError


def test_jobs_run_in_submission_order_and_all_before_close_returns():
    done = []
    writer = BackgroundWriter(max_pending=2)
    for i in range(50):
        writer.submit(lambda i=i: (time.sleep(0.001 if i % 7 == 0 else 0), done.append(i)))
    writer.close()
    assert done == list(range(50))


def test_jobs_run_off_the_calling_thread():
    names = []
    with BackgroundWriter(name="bg-test") as writer:
        writer.submit(lambda: names.append(threading.current_thread().name))
    assert names == ["bg-test"]


def test_queue_is_bounded_so_a_slow_job_throttles_the_submitter():
    release = threading.Event()
    writer = BackgroundWriter(max_pending=1)
    writer.submit(release.wait)          # taken by the worker, blocks it
    time.sleep(0.05)
    writer.submit(lambda: None)          # fills the one pending slot
    blocked = threading.Thread(target=writer.submit, args=(lambda: None,))
    blocked.start()
    time.sleep(0.05)
    assert blocked.is_alive()            # the third waits for room
    release.set()
    blocked.join(timeout=5)
    assert not blocked.is_alive()
    writer.close()


def test_a_failed_job_raises_the_same_error_in_the_main_thread_on_the_next_submit():
    error = BemtrackError("out/overlays/003.png: cannot write PNG (No space left on device)")
    ran = []

    def fail():
        raise error
    writer = BackgroundWriter()
    writer.submit(fail)
    time.sleep(0.05)
    with pytest.raises(BemtrackError) as caught:
        writer.submit(lambda: ran.append(1))
    assert caught.value is error
    writer.close()                       # already reported: close does not raise it twice
    assert ran == []


def test_a_failure_not_yet_reported_is_raised_by_close_and_later_jobs_are_skipped():
    ran = []
    writer = BackgroundWriter(max_pending=8)
    writer.submit(lambda: ran.append("before"))
    writer.submit(lambda: (_ for _ in ()).throw(OSError("disk")))
    writer.submit(lambda: ran.append("after"))
    with pytest.raises(OSError, match="disk"):
        writer.close()
    assert ran == ["before"]
    writer.close()                       # idempotent


def test_leaving_the_block_on_an_interrupt_still_finishes_the_queued_jobs():
    done = []
    with pytest.raises(KeyboardInterrupt), BackgroundWriter(max_pending=4) as writer:
        for i in range(4):
            writer.submit(lambda i=i: (time.sleep(0.01), done.append(i)))
        raise KeyboardInterrupt
    assert done == [0, 1, 2, 3]


def test_submit_after_close_is_refused():
    writer = BackgroundWriter()
    writer.close()
    with pytest.raises(RuntimeError, match="closed"):
        writer.submit(lambda: None)


@pytest.mark.slow
def test_run_writer_writes_every_overlay_by_the_end_of_the_run(tmp_path):
    from pathlib import Path

    from bemtrack_cli import pipeline
    from bemtrack_cli.config import load_config
    repo = Path(__file__).resolve().parents[1]
    config = load_config(repo / "configs" / "gripper.yaml")
    summary = pipeline.run_track(repo / "sample_data" / "gripper" / "control", config, tmp_path / "run")
    assert summary.frames == 8
    assert sorted(p.name for p in (tmp_path / "run" / "overlays").glob("*.png")) == \
        [f"{i:03d}.png" for i in range(8)]


def test_an_overlay_write_error_is_the_same_clean_cli_error(tmp_path, monkeypatch):
    from pathlib import Path

    from click.testing import CliRunner

    from bemtrack_cli import files
    from bemtrack_cli.cli import main

    def no_space(path, indices, palette):
        raise BemtrackError(f"{path}: cannot write PNG (No space left on device); check the "
                            "folder is writable")
    monkeypatch.setattr(files, "write_indexed_png", no_space)     # what the overlays use
    repo = Path(__file__).resolve().parents[1]
    result = CliRunner().invoke(main, ["track", str(repo / "sample_data" / "gripper" / "control"),
                                       "-c", str(repo / "configs" / "gripper.yaml"),
                                       "-o", str(tmp_path / "run"), "-q"])
    assert result.exit_code == 1
    assert "Error: " in result.output and "cannot write PNG (No space left on device)" in result.output
    assert "overlays" in result.output and "Traceback" not in result.output


# --- InlineWriter: the same interface for batch rows, every job in the calling thread ---------

def test_inline_jobs_run_at_once_in_order_in_the_calling_thread():
    done = []
    with InlineWriter() as writer:
        for i in range(5):
            writer.submit(lambda i=i: done.append((i, threading.current_thread().name)))
            assert len(done) == i + 1                 # ran before submit returned
    assert done == [(i, threading.current_thread().name) for i in range(5)]


def test_an_inline_failure_is_raised_by_its_submit_and_by_every_later_one():
    error = BemtrackError("out/overlays/003.png: cannot write PNG (No space left on device)")
    ran = []

    def fail():
        raise error
    writer = InlineWriter()
    with pytest.raises(BemtrackError) as caught:
        writer.submit(fail)
    assert caught.value is error
    with pytest.raises(BemtrackError) as again:
        writer.submit(lambda: ran.append(1))
    assert again.value is error and ran == []
    writer.close()                                    # nothing left to raise
    writer.close()


def test_inline_submit_after_close_is_refused():
    writer = InlineWriter()
    writer.close()
    with pytest.raises(RuntimeError, match="closed"):
        writer.submit(lambda: None)
