"""experiments.generalise: cached renders of harder settings, one table of Table I per setting."""

from __future__ import annotations

import json

from experiments import generalise
from tests._checkpoints import assert_clear_error, write_checkpoint


def test_help_and_bad_arguments(tmp_path, capsys):
    assert generalise.main(["--help"]) == 0
    assert "dark" in capsys.readouterr().out
    write_checkpoint(tmp_path / "run", grid=(2, 2))
    code = generalise.main(["--checkpoint", str(tmp_path / "run"), "--settings", "default,foggy"])
    assert_clear_error(code, capsys.readouterr().err, "unknown setting(s) foggy")
    code = generalise.main(["--checkpoint", str(tmp_path / "nope")])
    assert_clear_error(code, capsys.readouterr().err, "does not exist")


def test_renders_once_and_scores_every_setting(tmp_path, capsys):
    write_checkpoint(tmp_path / "run", grid=(2, 2))
    argv = ["--checkpoint", str(tmp_path / "run"), "--samples", "12", "--seed", "3", "--settings", "dark",
            "--cache", str(tmp_path / "cache"), "--workers", "1", "--json", str(tmp_path / "g.json")]
    assert generalise.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("rendering 12 images of seed 3") == 2  # default and dark
    assert "E_d (m)" in out and "recall" in out
    result = json.loads((tmp_path / "g.json").read_text())
    assert list(result["columns"]) == ["default", "dark"]
    assert result["columns"]["dark"]["photometric"] == {"exposure": 0.25}
    assert result["columns"]["dark"]["images"] == 12
    assert json.loads((tmp_path / "cache" / "s3-n12-160x120-dark" / "photometric.json").read_text())[
        "exposure"] == 0.25
    assert generalise.main(argv) == 0
    assert "rendering 12 images" not in capsys.readouterr().out  # cached
