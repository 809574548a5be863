"""experiments.memorise: trains on N training images, scores the same images, says bad input plainly."""

import pytest

from experiments import memorise


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from gatejax.data import synthetic

    root = tmp_path_factory.mktemp("memo") / "d"
    synthetic.generate_dataset(root, samples=48, seed=4, workers=1, progress=False)
    return root


def test_memorise_reports_errors_on_the_images_it_trained_on(tiny, capsys):
    assert memorise.main(["--data", str(tiny), "--images", "8", "--epochs", "2", "--batch-size", "4",
                          "--bn-recalibration-batches", "1"]) == 0
    out = capsys.readouterr().out
    assert "8 training images" in out and "4 steps" in out and "per gate cell: E_c" in out


@pytest.mark.parametrize("argv,fragment", [
    (["--images", "0"], "--images must be >= 1"),
    (["--images", "100000"], "exceeds"),
    (["--images", "4"], "batch size 32 exceeds --images 4"),
    (["--epochs", "0"], "--epochs must be >= 1"),
])
def test_bad_arguments_are_one_line_errors(tiny, capsys, argv, fragment):
    assert memorise.main(["--data", str(tiny), *argv]) == 2
    assert fragment in capsys.readouterr().err
