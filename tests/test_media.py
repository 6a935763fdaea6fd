"""The clock plot: one curve per planned chunk of the episode, written as a PNG."""

import numpy as np

from secd_jax import media


def test_plot_clock_draws_one_curve_per_chunk_of_the_episode(tmp_path, monkeypatch):
    import matplotlib.axes

    drawn = []
    real_plot = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot", lambda self, *a, **k: drawn.append(a) or real_plot(self, *a, **k))
    phi = np.tile(np.linspace(0, 1, 16), (15, 1))  # 15 planned chunks recorded, the episode used 5 of them
    path = media.plot_clock(phi, length=37, n_execute=8, path=tmp_path / "sub" / "clock.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(drawn) == 5 + 1  # ceil(37 / 8) chunks + the uniform-clock reference
