import warnings

from tqdm import tqdm

from md_cli.progress import ShapeBar


class CountingBar(tqdm):
    updates = 0

    def update(self, n=1):
        CountingBar.updates += 1
        return super().update(n)


def test_shape_bar_feeds_tqdm_in_tenths_and_never_past_the_total(tmp_path):
    with open(tmp_path / "log", "w") as log, warnings.catch_warnings():
        warnings.simplefilter("error")  # tqdm's "clamping frac" warning would raise
        bar = CountingBar(total=3, file=log)
        shapes = ShapeBar(bar)
        for _ in range(3 * 161):  # steps whose fractions overshoot the total
            shapes.update(1 / 160)
        assert bar.n == 3
        assert CountingBar.updates <= 30  # one per tenth of a shape, not one per step
        shapes.finish()
        bar.close()
