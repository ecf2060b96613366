"""``occsim render``: tests that look at the pixels of what it draws."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import shapely
from matplotlib import colormaps
from matplotlib import image as mpimg
from matplotlib.colors import to_rgb

from occsim.errors import OccsimError
from occsim.occlusion.config import OccludeConfig
from occsim.occlusion.samples import make_sample
from occsim.render import COLORS, MODE_CMAP, Prediction, draw_predictions, draw_sample, render, render_dataset
from occsim.scene import Scene
from occsim.womd.convert import convert
from tests.factories import box_scene, run_cli, write_scenarios
from tests.test_occlude import queue_scenario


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
    return box_scene(np.zeros((0, 5)), scenario_id="empty", sdc=-1)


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
    run = run_cli("render", scenes, "--id", "nope", "--out", tmp_path / "x.png")
    assert run.returncode == 1
    assert "no scenario 'nope'" in run.stderr and "occsim info" in run.stderr and "--ids" in run.stderr


def fan_prediction(anchors: np.ndarray, p_occ: np.ndarray, mode_probs: np.ndarray) -> Prediction:
    """Mode k of every anchor runs 10 m straight out at 2 pi k / K: a fan, each mode told apart by its end."""
    n, k = mode_probs.shape
    angle = 2 * np.pi * np.arange(k) / k
    along = np.linspace(0.0, 10.0, 40)
    traj = np.zeros((n, k, 40, 5))
    traj[..., 0] = anchors[:, None, None, 0] + np.cos(angle)[None, :, None] * along
    traj[..., 1] = anchors[:, None, None, 1] + np.sin(angle)[None, :, None] * along
    return Prediction(anchors, p_occ, mode_probs, traj)


def panel_shares(image: np.ndarray, color: str, rows: int, columns: int) -> np.ndarray:
    """(rows, columns): the share of each panel's pixels near a named colour."""
    near = pixels_near(image, color, 0.02)
    height, width = near.shape
    row_edges, column_edges = np.arange(rows + 1) * height // rows, np.arange(columns + 1) * width // columns
    return np.array(
        [
            [near[r0:r1, c0:c1].mean() for c0, c1 in zip(column_edges, column_edges[1:])]
            for r0, r1 in zip(row_edges, row_edges[1:])
        ]
    )


def test_compare_draws_the_four_observability_panels(scenes, tmp_path):
    image = mpimg.imread(render_dataset(scenes, tmp_path / "panel.png", compare=True, dpi=40))
    height, width = image.shape[:2]
    assert 3.2 < width / height < 4.8  # four square panels in a row, the legend below
    shade = panel_shares(image, "shadow", 1, 4)[0]
    full, partial, limited, occinf = shade
    assert full == 0 < occinf, shade  # full observability casts no shadow; occ. inf. shows one
    assert limited > partial and limited > occinf, shade  # every shadow is active at limited


def test_grid_draws_a_panel_per_scene(scenes, tmp_path):
    image = mpimg.imread(render_dataset(scenes, tmp_path / "sheet.png", grid=4, dpi=40))
    height, width = image.shape[:2]
    assert 0.7 < width / height < 1.4  # two by two
    assert (panel_shares(image, "vehicle", 2, 2) > 1e-4).all()  # each scene's vehicles, in its own panel


def test_predictions_are_drawn_by_probability(limited_sample, tmp_path):
    n = len(limited_sample.anchors)
    k = 3
    p_occ = np.where(limited_sample.anchor_is_occlusion, 0.9, 0.1)
    pred = fan_prediction(limited_sample.anchors, p_occ, np.full((n, k), 1 / k))
    fig, ax, image = draw_one(limited_sample, tmp_path / "p.png", pred)
    # the modes are drawn in the colormap's colour of their probability
    third = np.array(colormaps[MODE_CMAP](1 / 3)[:3])
    assert (np.abs(image[..., :3] - third) <= 0.05).all(axis=-1).sum() > 50
    with pytest.raises(ValueError, match="mode_probs"):
        Prediction(limited_sample.anchors, p_occ, np.zeros((n + 1, k)), pred.trajectories)


def test_only_the_likely_modes_of_likely_anchors_are_drawn_and_by_their_probability():
    import matplotlib.pyplot as plt

    k = 12
    mode_probs = np.zeros((4, k))
    mode_probs[0, :6] = [0.05, 0.5, 0.03, 0.25, 0.12, 0.05]  # top 3: modes 1, 3, 4
    mode_probs[1, :6] = [0.6, 0.3, 0.04, 0.03, 0.02, 0.01]  # only two carry 10%: modes 0, 1
    mode_probs[2, :6] = [0.5, 0.3, 0.1, 0.05, 0.03, 0.02]  # an unlikely anchor: none
    mode_probs[3] = 1 / k  # no mode carries 10%: the first of the most likely
    anchors = np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0], [-30.0, 0.0]])
    pred = fan_prediction(anchors, np.array([0.9, 0.6, 0.2, 0.9]), mode_probs)
    fig, ax = plt.subplots()
    modes = draw_predictions(ax, pred, min_occupancy=0.5, top_modes=3, min_mode_prob=0.1)
    with pytest.raises(ValueError, match="top_modes"):
        draw_predictions(ax, pred, top_modes=0)
    plt.close(fig)
    ends = np.array([seg[-1] for seg in modes.get_segments()])
    all_ends = pred.trajectories[:, :, -1, :2]
    drawn = [np.unravel_index(np.argmin(np.linalg.norm(all_ends - e, axis=-1)), (4, k)) for e in ends]
    assert sorted((int(a), int(m)) for a, m in drawn) == [(0, 1), (0, 3), (0, 4), (1, 0), (1, 1), (3, 0)]
    probs = np.array([mode_probs[a, m] for a, m in drawn])
    np.testing.assert_allclose(modes.get_array(), probs)
    assert modes.get_cmap().name == MODE_CMAP and (modes.norm.vmin, modes.norm.vmax) == (0.0, 1.0)
    assert (np.diff(modes.get_array()) >= 0).all(), "the likely modes are drawn last, on top"


@pytest.mark.parametrize("panels", [1, 4])
def test_the_title_legend_and_colorbar_lie_inside_the_image(limited_sample, tmp_path, panels):
    n = len(limited_sample.anchors)
    probs = np.array([0.55, 0.25, 0.12, 0.05, 0.03])
    pred = fan_prediction(limited_sample.anchors, np.full(n, 0.9), np.tile(probs, (n, 1)))
    title = "9a823c9aab911f8c t=10 p=1"
    path = render(
        [(lambda ax, item, range_m, title: draw_sample(ax, item, range_m, title, pred), limited_sample, title)]
        * panels,
        tmp_path / "p.png",
        dpi=60,
        columns=int(np.ceil(np.sqrt(panels))),
    )
    image = mpimg.imread(path)[..., :3]
    # a title or legend cut at the canvas edge leaves its ink on the outermost pixels
    border = np.concatenate([image[0], image[-1], image[:, 0], image[:, -1]])
    assert (border == 1.0).all()
    # and the colorbar is there: its likely end, a colour no drawn mode (at most 0.55) has
    likely = np.array(colormaps[MODE_CMAP](0.9)[:3])
    assert (np.abs(image - likely) <= 0.06).all(axis=-1).sum() > 20
