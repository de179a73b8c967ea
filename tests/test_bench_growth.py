"""scripts/bench_growth.py's tables from a run's series.csv (``--series``, how a run made in
pieces with ``hpccell run --restart latest`` is reported): a small hand-made series whose
bins are counted by hand."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import bench_growth  # noqa: E402

HEADER = ("time,n_cells,n_divisions,n_deaths,n_quiescent,radius_um,mean_pressure_kPa,max_pressure_kPa,newton_its,"
          "wall_s\n")


def _series(path: Path, rows) -> Path:
    path.write_text(HEADER + "".join(f"{t},{n},0,0,0,3.0,0.1,0.2,{its},{w}\n" for t, n, its, w in rows))
    return path


def test_bins_of_a_series_are_counted_by_the_cells_a_step_started_with(tmp_path):
    # steps: 1 cell (0 -> 0.5 h), 1 cell (-> 1.0 h, 2 cells at its end), then 2 cells twice
    _series(tmp_path / "series.csv", [(0.5, 1, 2, 1.0), (1.0, 2, 4, 2.0), (1.5, 2, 6, 4.0), (1.75, 20, 8, 8.0)])
    rows = bench_growth.read_series(str(tmp_path))  # the folder or the file
    assert len(rows) == 4 and rows[-1][1] == 20
    (b,) = bench_growth.bin_table(rows)  # every step started with at most 15 cells
    assert b["bin"] == [1, 15] and b["steps"] == 4 and b["newton_its"] == 20
    assert b["its_per_step"] == pytest.approx(5.0)
    assert b["its_per_half_hour"] == pytest.approx(20 / (1.75 / 0.5))
    assert b["wall_s"] == pytest.approx(8.0)
    cell_hours = 1 * 0.5 + 1 * 0.5 + 2 * 0.5 + 2 * 0.25
    assert b["ms_per_cell_per_hour"] == pytest.approx(1e3 * 8.0 / cell_hours)
    # a step counts where its cells were at its start: 1 (the start) and 16, not 70
    f2 = _series(tmp_path / "b.csv", [(0.5, 16, 3, 1.0), (1.0, 70, 5, 3.0)])
    b1, b16 = bench_growth.bin_table(bench_growth.read_series(str(f2)))
    assert (b1["bin"], b1["steps"], b1["newton_its"]) == ([1, 15], 1, 3)
    assert (b16["bin"], b16["steps"], b16["newton_its"]) == ([16, 63], 1, 5)
    assert b16["ms_per_cell_per_hour"] == pytest.approx(1e3 * 2.0 / (16 * 0.5))


def test_series_command_prints_the_table_and_writes_json(tmp_path):
    _series(tmp_path / "series.csv", [(0.5, 1, 2, 1.0), (1.0, 2, 4, 2.0)])
    out = tmp_path / "t.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_growth.py"), "--series", str(tmp_path),
                        "--targets", "2", "5", "--json", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "| 1-15 | 2 | 3.0 |" in r.stdout
    (row,) = json.loads(out.read_text())["rows"]
    assert row["cells"] == 2 and row["newton_its"] == 6 and row["reached"]["2"]["wall_s"] == 2.0
    assert row["reached"]["5"] is None


def test_series_of_another_kind_of_run_is_refused_with_the_file_named(tmp_path):
    (tmp_path / "series.csv").write_text("time,x\n0.5,1\n")
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_growth.py"), "--series", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "series.csv" in r.stderr and "10 columns" in r.stderr
