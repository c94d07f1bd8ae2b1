"""The camera feed behind the console's camera panel: the redraw and the animation threads both draw it, and
the panel must end on the newest frame (CI once saw it stay on the frame before the retraction)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.console.live_feeds import CameraFeed

K = CameraIntrinsics(160, 120, 150.0, 150.0, 80.0, 60.0)


def _frame(grey: int) -> RGBDFrame:
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, -0.3]
    return RGBDFrame(np.full((K.height, K.width), 0.3, np.float32), np.full((K.height, K.width, 3), grey, np.uint8),
                     K, pose)


def test_a_slow_drawing_of_an_older_frame_never_lands_after_a_newer_one():
    feed, shown = CameraFeed(), []
    feed.on_frame(_frame(50))
    read, release = threading.Event(), threading.Event()

    def slow_tool_tip(_k: CameraIntrinsics) -> tuple[float, float]:
        read.set()  # frame 1 is read; the drawing is held here until released
        assert release.wait(30)
        return (10.0, 10.0)

    def show(rgb, depth, caption):
        shown.append((caption, rgb))

    older = threading.Thread(target=feed.draw_if_changed, args=(None, slow_tool_tip, show))
    older.start()
    assert read.wait(30)
    feed.on_frame(_frame(200))  # the frame after the retraction comes while frame 1 is being drawn
    newer = threading.Thread(target=feed.draw_if_changed, args=(None, None, show))
    newer.start()
    newer.join(0.5)
    assert newer.is_alive()  # it waits for its turn instead of drawing beside the older drawing
    release.set()
    older.join(30)
    newer.join(30)
    assert [caption.split()[:2] for caption, _ in shown] == [["Frame", "1"], ["Frame", "2"]]
    assert shown[-1][1].mean() > shown[0][1].mean()  # the last image shown is the newer (brighter) frame
    assert not feed.draw_if_changed(None, None, show)  # nothing new: nothing drawn


def test_a_drawing_that_fails_is_drawn_again():
    feed, shown = CameraFeed(), []
    feed.on_frame(_frame(90))

    def broken(rgb, depth, caption):
        raise RuntimeError("the panel went away")

    with pytest.raises(RuntimeError):
        feed.draw_if_changed(None, None, broken)
    assert feed.draw_if_changed(None, None, lambda rgb, depth, caption: shown.append(caption))
    assert len(shown) == 1 and shown[0].startswith("Frame 1 (160 x 120")
    assert not feed.draw_if_changed(None, None, lambda rgb, depth, caption: shown.append(caption))


def test_nothing_is_drawn_before_the_first_frame():
    assert not CameraFeed().draw_if_changed(None, None, lambda rgb, depth, caption: pytest.fail("drew nothing"))
