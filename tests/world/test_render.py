"""Camera and BEV sanity: agents appear where they should and nearer ones occlude."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from services.world.render import PALETTES
from services.world.sim import World
from shared.messages import ObjectClass
from tests.world.helpers import make_world


def cargo(s, lane=0, h=1.0, L=1.0, W=1.0, name="box"):
    return {
        "name": name,
        "cls": "unknown",
        "lane": lane,
        "s_m": s,
        "length_m": L,
        "width_m": W,
        "height_m": h,
        "behaviour": {"kind": "static", "event": "none"},
    }


def diff_mask(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).sum(axis=2) > 30


def test_agent_in_front_appears_in_the_centre():
    empty = make_world([]).render_camera()
    img = make_world([cargo(25.0)]).render_camera()
    assert empty.shape == (240, 320, 3) and empty.dtype == np.uint8
    mask = diff_mask(img, empty)
    ys, xs = np.nonzero(mask)
    assert len(xs) > 20
    assert 0.4 * 320 < xs.mean() < 0.6 * 320
    assert 0.3 * 240 < ys.mean() < 0.7 * 240


def test_nearer_object_occludes_farther_one():
    far_only = make_world([cargo(35.0, h=1.0, name="far")])
    both = make_world(
        [cargo(35.0, h=1.0, name="far"), cargo(20.0, h=2.5, L=1.0, W=3.0, name="near")]
    )
    far_cols = {PALETTES[ObjectClass.UNKNOWN][int(c)] for c in far_only.colour}
    empty = make_world([]).render_camera()
    far_mask = diff_mask(far_only.render_camera(), empty)
    img = both.render_camera()
    # where the far box was drawn, the near box now covers it: its colour is gone there
    near_col = np.array(PALETTES[ObjectClass.UNKNOWN][int(both.colour[1])])
    covered = img[far_mask]
    assert far_mask.sum() > 10
    shades = np.stack([near_col * s for s in (0.7, 0.85, 1.0)]).astype(int)
    close = np.abs(covered[:, None, :].astype(int) - shades[None]).sum(axis=2).min(axis=1) < 12
    assert close.mean() > 0.9, far_cols


def test_camera_frame_is_jpeg_of_the_tick():
    w = World.from_scenario("logistics-easy", 0)
    w.step(3.0, 0.0)
    f = w.camera_frame(320, 240, quality=70)
    assert f.encoding == "jpeg" and f.tick == 1 and f.sim_time_s == w.time_s
    im = Image.open(io.BytesIO(f.data))
    assert im.size == (320, 240) and im.format == "JPEG"


def test_bev_image():
    w = World.from_scenario("highway-brake", 0)
    img = w.render_bev(px_per_m=4.0)
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[1] > 400
    crop = w.render_bev(px_per_m=5.0, around_ego_m=20.0)
    assert abs(crop.shape[0] - 200) <= 2 and abs(crop.shape[1] - 200) <= 2


def test_box_beside_the_camera_is_clipped_not_dropped():
    # a car in the left lane whose rear is behind the camera plane and front is ahead of it
    side = {
        "name": "side",
        "cls": "car",
        "lane": 1,
        "s_m": 11.5,
        "behaviour": {"kind": "static", "event": "none"},
    }
    mask = diff_mask(make_world([side]).render_camera(), make_world([]).render_camera())
    _ys, xs = np.nonzero(mask)
    assert len(xs) > 50
    assert xs.max() < 320 * 0.25  # on the left edge of the image


def test_a_world_that_rendered_is_freed_without_the_cyclic_gc() -> None:
    """The renderer must not hold its world strongly: the cycle kept every episode's map
    texture (~9 MB) of a serving world alive until a rare full collection."""
    import gc
    import weakref

    from services.world.sim import World

    w = World.from_scenario("logistics-easy", 0)
    w.camera_frame(64, 48)
    ref = weakref.ref(w)
    gc.disable()
    try:
        del w
        assert ref() is None
    finally:
        gc.enable()


def test_camera_jpeg_is_the_jpeg_of_the_camera_image() -> None:
    """The frame a world publishes or serves skips the array copy of the drawn image, and
    must still be the very bytes of encoding the camera image (with agents in view, and of
    an empty road where nothing is drawn)."""
    for agents in ([cargo(25.0), cargo(12.0, lane=1, h=2.0)], []):
        w = make_world(agents)
        r = w._get_renderer()
        for _ in range(3):
            scene = r.scene()
            want = r.jpeg(r.camera(320, 240, scene), 80)
            assert r.camera_jpeg(320, 240, 80, scene) == want
            assert w.camera_frame(320, 240, 80, scene).data == want
            w.step(2.0, 0.05)
