"""``softsense inspect`` through the CLI entry point."""

from __future__ import annotations

import json

from softsense.capture import write_nexus
from softsense.cli import main


def test_cli_inspect_table_and_json(tmp_path, capture, capsys):
    (p,) = write_nexus(capture, tmp_path / "a.csv")
    assert main(["inspect", str(p)]) == 0
    out = capsys.readouterr().out
    assert "Trajectories" in out and "4 at 100 Hz" in out and "14 channels at 1000 Hz" in out
    assert main(["inspect", str(p), "--json"]) == 0
    files = json.loads(capsys.readouterr().out)["files"]
    assert files[0]["markers"]["gaps"] == capture.markers.n_gaps


def test_cli_inspect_error_exit_2(tmp_path, capsys):
    p = tmp_path / "bad.csv"
    p.write_text("Trajectories\n100\n,,a:b,,\nFrame,Sub Frame,X,Y,Z\n,,mm,mm,mm\n1,0,1,2,oops\n")
    assert main(["inspect", str(p)]) == 2
    err = capsys.readouterr().err
    assert "line 6" in err and "oops" in err and err.count("\n") == 1
