"""The README's five-minute tour, command by command, as a user would type it (in a fresh folder)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from typer.testing import CliRunner

README = Path(__file__).resolve().parents[1] / "README.md"


def tour_commands() -> list[list[str]]:
    """The ``lidpm-data`` lines of the bash block under "## A five-minute tour", comments removed."""
    text = README.read_text()
    section = text[text.index("## A five-minute tour"):]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    cmds = []
    for line in block.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            argv = shlex.split(line)
            assert argv[0] == "lidpm-data", line
            cmds.append(argv[1:])
    return cmds


def test_the_tour_is_a_list_of_commands():
    cmds = tour_commands()
    assert [c[0] for c in cmds] == ["synth", "build", "info", "resample", "complete", "evaluate"]


@pytest.mark.slow
def test_the_readme_tour_runs(tmp_path, monkeypatch):
    """Every tour command exits 0 and leaves what the README says: a store, a 32-beam tree of the scenes, a run
    with its resimulated scans, a report."""
    from lidpm_data.formats import kitti
    from lidpm_data.store import open_store
    from pipelines.cli import app

    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    for argv in tour_commands():
        res = runner.invoke(app, argv)
        assert res.exit_code == 0, f"lidpm-data {' '.join(argv)}\n{res.output}"
    store = open_store(tmp_path / "world.zarr")
    assert len(store.scan_keys("sample")) == 12
    assert sorted(store.run_keys("lidpm")) == [("00", 4), ("00", 8)]
    assert len(kitti.open_sequence(tmp_path / "w32", "00")) == 12
    assert (tmp_path / "w32" / "sequences" / "00" / "source").is_dir()  # each point's provenance
    assert any((tmp_path / "report").iterdir())
