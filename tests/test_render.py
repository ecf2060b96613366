"""``occsim render``: tests that look at the pixels of what it draws."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import shapely
from matplotlib import image as mpimg
from matplotlib.colors import to_rgb

from occsim.convert import convert
from occsim.errors import OccsimError
from occsim.observability import OccludeConfig, make_sample
from occsim.render import COLORS, Prediction, draw_sample, render, render_dataset
from occsim.scene import LaneLinks, LaneNeighbors, MapFeatures, Ragged, Scene, Signals, Tracks
from tests.factories import write_scenarios
from tests.test_occlude import queue_scenario

OCCSIM = [sys.executable, "-m", "occsim.cli"]


def pixels_near(image: np.ndarray, color: str, tolerance: float = 0.03) -> np.ndarray:
    """(H, W) bool: pixels within ``tolerance`` of a named colour."""
    return (np.abs(image[..., :3] - np.array(to_rgb(COLORS[color]))) <= tolerance).all(axis=-1)


def data_pixel(fig_ax, xy) -> tuple[int, int]:
    ax = fig_ax
    x, y = ax.transData.transform(xy)
    height = ax.figure.bbox.height
    return int(round(height - y)), int(round(x))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("render")
    path = write_scenarios(folder / "q.tfrecord", [queue_scenario(i) for i in range(4)])
    out = folder / "scenes"
    convert([str(path)], out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def limited_sample(scenes):
    from occsim.datasets.scenes import read_scenes

    scene = next(iter(read_scenes(scenes)))
    return make_sample(scene, scene.sdc_index, 10, OccludeConfig(prob=1.0))


def points_in(region, count: int, seed: int) -> np.ndarray:
    """Random points inside a region."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = region.bounds
    xy = rng.uniform([x0, y0], [x1, y1], (count * 50, 2))
    return xy[shapely.contains_xy(region, xy[:, 0], xy[:, 1])][:count]


def draw_one(sample, path, prediction=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), dpi=150)
    draw_sample(ax, sample, 60.0, None, prediction)
    fig.savefig(path, dpi=150)
    image = mpimg.imread(path)
    return fig, ax, image


def share_in_box(image, ax, sample, i, color) -> float:
    """The share of the pixels inside agent i's box that have the colour."""
    from matplotlib.path import Path as MplPath

    from occsim.geometry import box_corners

    box = np.concatenate([sample.history[i, -1, :3], sample.size[i]])
    corners = np.array([data_pixel(ax, c) for c in box_corners(box[None])[0]])
    rows, cols = np.mgrid[: image.shape[0], : image.shape[1]]
    inside = MplPath(corners).contains_points(np.column_stack([rows.ravel(), cols.ravel()])).reshape(rows.shape)
    return pixels_near(image, color)[inside].mean()


def test_hidden_agents_are_drawn_grey_inside_their_box(limited_sample, tmp_path):
    sample = limited_sample
    vehicles = sample.agent_type == 1
    hidden = np.flatnonzero(sample.hidden[:, -1] & vehicles)
    assert len(hidden), "the queue should hide someone at p = 1"
    fig, ax, image = draw_one(sample, tmp_path / "s.png")
    for i in hidden:
        assert share_in_box(image, ax, sample, i, "hidden") >= 0.3
    observed = np.flatnonzero(sample.observed[:, -1] & vehicles)[1:]
    for i in observed:
        assert share_in_box(image, ax, sample, i, "observed") >= 0.3
        assert share_in_box(image, ax, sample, i, "hidden") == 0


def test_shadows_are_shaded(limited_sample, tmp_path):
    sample = limited_sample
    fig, ax, image = draw_one(sample, tmp_path / "s.png")
    shade = pixels_near(image, "shadow", 0.06)
    # sample points well inside the occlusion, away from boxes and anchors
    inner = shapely.buffer(sample.occlusion, -2.0)
    rows_cols = [data_pixel(ax, p) for p in points_in(inner, 60, 0)]
    shaded = sum(shade[r - 1 : r + 2, c - 1 : c + 2].any() for r, c in rows_cols)
    assert len(rows_cols) and shaded >= 0.6 * len(rows_cols)
    # and a point in plain sight is not shaded
    clear = shapely.difference(shapely.Point(0, 0).buffer(50), shapely.buffer(sample.occlusion, 3.0))
    cleared = [data_pixel(ax, p) for p in points_in(clear, 20, 1)]
    assert sum(shade[r, c] for r, c in cleared) <= 2


def empty_scene() -> Scene:
    z = np.zeros((0, 91))
    zi = np.zeros(0, np.int64)
    ragged = Ragged(zi, np.zeros(1, np.int64))
    return Scene(
        scenario_id="empty",
        timestamps=np.arange(91) * 0.1,
        current_time_index=10,
        sdc_index=-1,
        predict_index=zi.astype(np.int32),
        predict_difficulty=zi.astype(np.int8),
        objects_of_interest=zi,
        tracks=Tracks(zi, zi.astype(np.int8), z, z, z, *(z.astype(np.float32),) * 6, z.astype(bool)),
        map=MapFeatures(
            zi,
            zi.astype(np.int8),
            zi.astype(np.int8),
            Ragged(np.zeros((0, 3)), np.zeros(1, np.int64)),
            np.zeros(0),
            np.zeros(0, bool),
            ragged,
            ragged,
            ragged,
            LaneLinks(*(zi,) * 6),
            LaneNeighbors(*(zi,) * 7, Ragged(np.zeros((0, 4)), np.zeros(1, np.int64))),
        ),
        signals=Signals(Ragged(zi, np.zeros(1, np.int64)), zi.astype(np.int8), np.zeros((0, 3))),
    )


def test_an_empty_scene_still_gives_a_valid_image(tmp_path):
    from occsim.render import draw_scene

    path = render([(draw_scene, empty_scene(), "empty")], tmp_path / "e.png", dpi=50)
    image = mpimg.imread(path)
    assert image.ndim == 3 and image.shape[0] > 50 and image.shape[1] > 50


def test_svg_parses_and_png_by_suffix(scenes, tmp_path):
    svg = render_dataset(scenes, tmp_path / "s.svg")
    root = ET.parse(svg).getroot()
    assert root.tag.endswith("svg") and len(list(root.iter())) > 50
    png = render_dataset(scenes, tmp_path / "s.png", dpi=40)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(OccsimError, match=".png or .svg"):
        render_dataset(scenes, tmp_path / "s.jpg")


def test_a_bad_id_says_how_to_find_valid_ones(scenes, tmp_path):
    run = subprocess.run(
        [*OCCSIM, "render", str(scenes), "--id", "nope", "--out", str(tmp_path / "x.png")],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 1
    assert "no scenario 'nope'" in run.stderr and "occsim info" in run.stderr and "--ids" in run.stderr


def test_compare_grid_and_predictions(scenes, limited_sample, tmp_path):
    assert render_dataset(scenes, tmp_path / "panel.png", compare=True, dpi=40).exists()
    assert render_dataset(scenes, tmp_path / "sheet.png", grid=4, dpi=40).exists()
    n = len(limited_sample.anchors)
    k = 3
    p_occ = np.where(limited_sample.anchor_is_occlusion, 0.9, 0.1)
    traj = np.zeros((n, k, 40, 5))
    traj[..., 0] = limited_sample.anchors[:, None, None, 0] + np.linspace(0, 10, 40)
    traj[..., 1] = limited_sample.anchors[:, None, None, 1]
    pred = Prediction(limited_sample.anchors, p_occ, np.full((n, k), 1 / k), traj)
    fig, ax, image = draw_one(limited_sample, tmp_path / "p.png", pred)
    assert pixels_near(image, "prediction", 0.25).sum() > 50
    with pytest.raises(ValueError, match="mode_probs"):
        Prediction(limited_sample.anchors, p_occ, np.zeros((n + 1, k)), traj)
