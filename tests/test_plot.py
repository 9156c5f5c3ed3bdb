"""pj.plot: drawings hold the scene's parts, plots show the numbers they claim, and
animations have the frames the target frame rate asks for. Trajectories are built
by hand (no rollout to compile), so these tests are quick."""

import subprocess
import sys

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.patches import Circle
from PIL import Image

import particlejax as pj
from particlejax import plot, scenes


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def swinging(T=101, t1=2.0):
    """A rod pendulum's bob swinging from one side to the other, by hand."""
    scene, _ = scenes.pendulum()
    t = np.linspace(0.0, t1, T)
    angle = np.pi / 2 * np.cos(np.pi * t / t1)
    bob = np.stack([np.sin(angle), -np.cos(angle)], -1)
    q = np.stack([np.zeros_like(bob), bob], axis=1)
    return scene, pj.Trajectory(t, q, np.zeros_like(q))


def segments(ax, linewidth=None):
    out = []
    for c in ax.collections:
        if isinstance(c, LineCollection) and len(c.get_segments()):
            if linewidth is None or c.get_linewidth()[0] == linewidth:
                out.append(c.get_segments())
    return out


def test_import_particlejax_does_not_import_matplotlib():
    code = "import sys, particlejax; print('matplotlib' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False"


def test_draw_rods_thick_and_springs_as_zigzags():
    scene, s0 = scenes.tinkertoy()
    ax = plot.draw(scene, s0)
    (rods,) = segments(ax)
    assert len(rods) == 4  # the hanging rod and the triangle's three
    np.testing.assert_allclose(rods[0], np.asarray(s0.q)[[0, 1]])
    assert ax.collections[1].get_linewidth()[0] > 2  # thick

    scene, s0 = scenes.spring(stretch=0.3)
    ax = plot.draw(scene, s0)
    (spring,) = segments(ax)
    zigzag = spring[0]
    assert len(zigzag) > 10  # teeth, not a straight line
    np.testing.assert_allclose(zigzag[[0, -1]], np.asarray(s0.q))
    # The teeth stand off the line between the ends, both ways.
    assert zigzag[:, 1].max() > 0.03 and zigzag[:, 1].min() < -0.03


def test_many_springs_are_thin_lines():
    scene, s0 = scenes.cloth(4, 4, links="springs")
    ax = plot.draw(scene, s0)
    (springs,) = segments(ax)
    assert len(springs) == 12 + 12 + 18  # 4 rows of 3, 4 columns of 3, 9 cells x 2
    assert all(len(s) == 2 for s in springs)


def test_particles_are_sized_by_mass_and_immovable_ones_are_squares():
    scene, s0 = scenes.double_pendulum(masses=(1.0, 3.0))
    ax = plot.draw(scene, s0)
    dots = [c for c in ax.collections if isinstance(c, PathCollection)]
    free = [c for c in dots if len(c.get_offsets()) == 2][0]
    sizes = free.get_sizes()
    assert sizes[1] == pytest.approx(3 * sizes[0])
    np.testing.assert_allclose(free.get_offsets(), np.asarray(s0.q[1:]))
    fixed = [c for c in dots if len(c.get_offsets()) == 1]
    np.testing.assert_allclose(fixed[-1].get_offsets(), [[0.0, 0.0]])


def test_wires_and_pins_are_drawn():
    scene, s0 = scenes.pendulum(how="circle", length=0.7)
    ax = plot.draw(scene, s0)
    (circle,) = [p for p in ax.patches if isinstance(p, Circle)]
    assert circle.get_radius() == pytest.approx(0.7)

    scene, s0 = scenes.bead_on_wire("parabola", 0.5)
    ax = plot.draw(scene, s0)
    (wire,) = [c for c in ax.collections if hasattr(c, "allsegs")]
    xy = np.concatenate(wire.allsegs[0])
    np.testing.assert_allclose(xy[:, 1], xy[:, 0] ** 2 / 2, atol=2e-3)  # on it

    scene, s0 = scenes.pendulum(how="pin")
    ax = plot.draw(scene, s0)
    pins = [
        c
        for c in ax.collections
        if isinstance(c, PathCollection) and c.get_sizes().size == 1
    ]
    assert any(np.allclose(c.get_offsets(), [[0.0, 0.0]]) for c in pins)


def test_draw_a_3d_cloth_and_save_it(tmp_path):
    scene, s0 = scenes.cloth(3, 3)
    ax = plot.draw(scene, s0, view=(0.0, 0.0), t=1.5)
    (rods,) = segments(ax)
    # Seen from the front, the picture is the x-y plane.
    ends = np.asarray(s0.q)[scenes.grid_edges(3, 3)[0]][:, :2]
    np.testing.assert_allclose(np.stack([s[0] for s in rods]), ends, atol=1e-12)
    ax.figure.savefig(tmp_path / "cloth.png")
    assert (tmp_path / "cloth.png").stat().st_size > 1000
    assert "1.50" in ax.texts[0].get_text()


def test_project_turns_and_tilts():
    x = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(plot.to_screen(x, (0.0, 0.0)), [1.0, 2.0])
    np.testing.assert_allclose(plot.to_screen(x, (90.0, 0.0)), [3.0, 2.0])
    np.testing.assert_allclose(plot.to_screen(x, (0.0, 90.0)), [1.0, 3.0], atol=1e-12)
    np.testing.assert_array_equal(plot.to_screen(x[:2]), x[:2])  # 2D: as it is
    with pytest.warns(DeprecationWarning, match="to_screen"):
        np.testing.assert_array_equal(plot.project(x[:2]), x[:2])  # the old name


def test_energy_and_violation_plot_the_numbers():
    scene, traj = swinging(T=11)
    # Stretch the rod by known amounts and drop the bob: C and E change known ways.
    stretch = np.linspace(0.0, 0.1, 11)
    q = np.asarray(traj.q).copy()
    q[:, 1] *= (1 + stretch)[:, None]
    traj = pj.Trajectory(traj.t, q, traj.v)
    ax = plot.violation(scene, traj)
    c = ax.lines[0].get_ydata()
    np.testing.assert_allclose(c[1:], ((1 + stretch) ** 2 - 1)[1:] / 2)
    assert np.isnan(c[0])  # zero: left off the log axis

    ax = plot.energy(scene, traj, relative=False)
    expected = 9.81 * (q[:, 1, 1] - q[0, 1, 1])  # at rest: E = m g y
    np.testing.assert_allclose(ax.lines[0].get_ydata(), expected)
    fig = plot.diagnostics(scene, traj)
    assert len(fig.axes) == 2


def test_frame_indices_follow_the_frame_rate():
    t = np.linspace(0.0, 2.0, 201)
    np.testing.assert_array_equal(plot.frame_indices(t, fps=10), np.arange(0, 201, 10))
    np.testing.assert_array_equal(
        plot.frame_indices(t, fps=10, speed=2.0), np.arange(0, 201, 20)
    )
    assert len(plot.frame_indices(t, fps=10, max_frames=5)) == 5
    # Saved more sparsely than the frame rate: each row once, never repeated.
    np.testing.assert_array_equal(plot.frame_indices(t[::50], fps=100), np.arange(5))
    with pytest.raises(ValueError, match="fps"):
        plot.frame_indices(t, fps=0)


def test_animate_a_gif_at_the_frame_rate(tmp_path):
    scene, traj = swinging(T=201, t1=2.0)
    path = plot.animate(scene, traj, tmp_path / "swing.gif", fps=10, dpi=40)
    gif = Image.open(path)
    assert gif.n_frames == 21  # 2 s at 10 frames a second, both ends: not 201
    assert gif.info["duration"] == pytest.approx(100, abs=10)  # ms a frame

    def bob_x(k):
        gif.seek(k)
        rgb = np.asarray(gif.convert("RGB"), dtype=int)
        blue = (rgb[..., 2] > 120) & (rgb[..., 0] < 100)
        return np.nonzero(blue)[1].mean() / rgb.shape[1]

    # The bob swings from the right of the picture to the left.
    assert bob_x(0) > 0.7 and bob_x(20) < 0.3


def test_animate_html_and_formats(tmp_path):
    scene, traj = swinging(T=21, t1=1.0)
    html = plot.animate(scene, traj, fps=5, dpi=30)
    text = html if isinstance(html, str) else html.data
    assert "<script" in text
    path = plot.animate(scene, traj, tmp_path / "swing.html", fps=5, dpi=30)
    assert "<script" in path.read_text()
    with pytest.raises(ValueError, match="suffix"):
        plot.animate(scene, traj, tmp_path / "swing.avi")
    from matplotlib import animation

    if not animation.writers.is_available("ffmpeg"):
        with pytest.raises(RuntimeError, match="ffmpeg"):
            plot.animate(scene, traj, tmp_path / "swing.mp4")
    else:
        path = plot.animate(scene, traj, tmp_path / "swing.mp4", fps=5, dpi=30)
        assert path.stat().st_size > 0


def test_animate_a_3d_trajectory_with_trails(tmp_path):
    scene, s0 = scenes.cloth(3, 3)
    q = np.asarray(s0.q)[None] + np.linspace(0, -0.5, 6)[:, None, None] * [0, 1, 0]
    q[:, [0, 2]] = np.asarray(s0.q)[[0, 2]]
    traj = pj.Trajectory(np.linspace(0, 0.5, 6), q, np.zeros_like(q))
    path = plot.animate(scene, traj, tmp_path / "c.gif", fps=10, trail=3, dpi=30)
    assert Image.open(path).n_frames == 6


def test_diagnostics_draw_only_what_the_scene_has():
    scene, _ = scenes.spring()
    t = np.linspace(0.0, 1.0, 11)
    q = np.zeros((11, 2, 2))
    q[:, 1, 0] = 1.1 + 0.1 * np.cos(10 * t)
    fig = plot.diagnostics(scene, pj.Trajectory(t, q, np.zeros_like(q)))
    (ax,) = fig.axes  # no constraints: no empty violation panel
    assert ax.get_title() == "energy drift"
    scene, traj = swinging(T=11)
    titles = [a.get_title() for a in plot.diagnostics(scene, traj).axes]
    assert titles == ["energy drift", "constraint violation"]


def test_the_html_player_loads_nothing_from_the_network(tmp_path):
    import base64
    import json
    import re

    scene, traj = swinging(T=21, t1=1.0)
    path = plot.animate(scene, traj, tmp_path / "swing.html", fps=5, dpi=30)
    notebook = plot.animate(scene, traj, fps=5, dpi=30)
    rows = plot.frame_indices(traj.t, 5.0)
    for text in (path.read_text(), getattr(notebook, "data", notebook)):
        assert not re.search(r"(https?:)?//[\w.-]+\.\w+/", text.replace("\\/", "/"))
        assert "<link" not in text and "src=" not in text and "import(" not in text
        assert text.count("function pjPlayer(") == 1  # the scripts, inlined
        assert "function pjDraw(" in text
        # the frames' positions are in the file, as float32
        found = re.search(r"pjPlayer\(document[^,]*, (\{.*\})\);", text)
        data = json.loads(found[1])
        q = np.frombuffer(base64.b64decode(data["q"]), "<f4")
        np.testing.assert_allclose(
            q.reshape(len(rows), 2, 2), np.asarray(traj.q)[rows], atol=1e-6
        )
        np.testing.assert_allclose(data["t"], np.asarray(traj.t)[rows])
        assert len(data["curves"]["energy"]) == len(traj.t)
