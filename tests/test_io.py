"""Readers of shared/DATA.md files: every bad file gives one line naming file, row, column."""

import warnings

import numpy as np
import pytest

from hydrapos.cli import main
from hydrapos.io import DataError, read_log, read_points
from hydrapos.io.tables import ExtraColumnsWarning

LOG = "time_s,valve_cmd,p_in_mpa,p_out_mpa,x_mm\n0.0000,0,20,0.1,0\n0.0005,1,19.5,0.2,\n0.0010,1,19.4,0.2,0.1\n"
POINTS = "pipe,direction,p_in_mpa,p_out_mpa,flow_lpm,load_kn\nDN20,extend,10,0.1,190,0\nDN20,retract,10,0.1,80,5\n"


def write(tmp_path, text, name="f.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_a_good_log_in_si_with_gaps_kept(tmp_path):
    log = read_log(write(tmp_path, LOG))
    assert len(log) == 3
    np.testing.assert_allclose(log.channels["p_in"], [20e6, 19.5e6, 19.4e6])
    assert np.isnan(log.channels["x"][1])  # an empty cell stays a gap, never dropped
    assert log.channels["x"][2] == pytest.approx(0.1e-3)
    assert list(log.valve_cmd) == [0, 1, 1]
    assert log.sample_rate == pytest.approx(2000.0)


BAD_LOGS = [
    ("time_s,valve_cmd,p_in_mpa\n0,0,1\n", "missing required column 'p_out_mpa'"),
    (LOG.replace("19.5,0.2", "19.5,high"), "row 3, column p_out_mpa: 'high' is not a number"),
    (LOG.replace("0.0010,1", "0.0005,1"), "row 4, column time_s: 0.0005 repeats the previous"),
    (LOG.replace("0.0010,1", "0.0002,1"), "row 4, column time_s: 0.0002 goes back from the previous"),
    (LOG.replace("0.0005,1", "0.0005,2"), "row 3, column valve_cmd: 2 is not -1, 0 or +1"),
    (LOG.replace("0.0005,1", ",1"), "row 3, column time_s: a value is required"),
    (LOG.replace("0.0005,1", "inf,1"), "row 3, column time_s: inf is not a finite number"),
    ("", "the file is empty"),
    ("time_s,valve_cmd,p_in_mpa,p_out_mpa\n", "a header but no rows"),
]


@pytest.mark.parametrize("text, message", BAD_LOGS)
def test_bad_logs(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(DataError) as err:
        read_log(path)
    assert str(path) in str(err.value) and message in str(err.value), str(err.value)


def test_extra_columns_warn_and_are_ignored(tmp_path):
    with pytest.warns(ExtraColumnsWarning, match="operator"):
        log = read_log(write(tmp_path, LOG.replace("x_mm\n", "x_mm,operator\n").replace(",0\n", ",0,ann\n", 1)))
    assert "operator" not in log.channels


def test_a_simulated_parquet_log_round_trips(tmp_path, dn20):
    from hydrapos.sim.plant import Plant, Step

    r = Plant(dn20, seed=1).run([Step(0, 0.05), Step(1, 0.1)])[0]
    path = r.to_parquet(tmp_path / "run.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # true_* columns are known: no warning
        log = read_log(path)
    np.testing.assert_allclose(log.channels["p_in"], r.measured["p_in"], rtol=1e-12)
    np.testing.assert_allclose(log.truth["x"], r.true["x"], rtol=1e-12)
    assert log.metadata["seed"] == 1


def test_a_good_points_table(tmp_path):
    pts = read_points(write(tmp_path, POINTS))
    assert list(pts.direction) == ["extend", "retract"]
    assert pts.load[1] == pytest.approx(5e3) and pts.flow[0] == pytest.approx(190 / 60000)


BAD_POINTS = [
    (POINTS.replace(",flow_lpm", ",flw_lpm"), "missing required column 'flow_lpm'"),
    (POINTS.replace("retract", "sideways"), "row 3, column direction: 'sideways' is not extend or retract"),
    (POINTS.replace("190", "lots"), "row 2, column flow_lpm: 'lots' is not a number"),
    (POINTS.replace("190", "-5"), "row 2, column flow_lpm: -5 must be > 0"),
    (POINTS.replace("DN20,retract,10", "DN20,retract,0.05"), "row 3, column p_in_mpa: 0.05 must be above p_out_mpa"),
    (POINTS.replace("DN20,extend,10,0.1,190,0", "DN20,extend,10,0.1,190,"), "row 2, column load_kn: a value is required"),
    ("", "the file is empty"),
]


@pytest.mark.parametrize("text, message", BAD_POINTS)
def test_bad_points(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(DataError) as err:
        read_points(path)
    assert str(path) in str(err.value) and message in str(err.value), str(err.value)


def test_bad_file_from_the_command_line_is_one_line(tmp_path, capsys):
    path = write(tmp_path, POINTS.replace("190", "lots"))
    code = main(["calibrate", "points", str(path)])
    _, err = capsys.readouterr()
    assert code != 0 and err.count("\n") == 1 and "row 2, column flow_lpm" in err


FACE = ("time_s,cylinder,valve_cmd,p_in_mpa,p_out_mpa\n0.0000,A,0,20,0.1\n0.0000,B,0,21,0.1\n0.0005,A,1,19.5,0.2\n"
        "0.0005,B,0,21,0.1\n0.0010,A,1,19.4,0.2\n0.0010,B,-1,20,0.3\n")


def test_a_face_log_reads_every_cylinder_with_its_rows(tmp_path):
    from hydrapos.io import read_logs

    a, b = read_logs(write(tmp_path, FACE))
    assert (a.cylinder, b.cylinder) == ("A", "B")
    assert list(a.rows) == [0, 2, 4] and list(b.rows) == [1, 3, 5]  # the file's data rows, from 0
    np.testing.assert_allclose(b.channels["p_in"], [21e6, 21e6, 20e6])
    assert list(b.valve_cmd) == [0, 0, -1]
    assert [lg.cylinder for lg in read_logs(write(tmp_path, LOG, "one.csv"))] == [None]
    np.testing.assert_allclose(read_log(write(tmp_path, FACE), cylinder="B").channels["p_out"], [0.1e6, 0.1e6, 0.3e6])


@pytest.mark.parametrize("text, cylinder, message", [
    (FACE, None, "holds cylinders A, B; choose one"),
    (FACE, "C", "no cylinder 'C' (has: A, B)"),
    (LOG, "A", "no cylinder 'A' (no cylinder column: the file is one cylinder's log)"),
    # the file's row, not the row's place among its cylinder's (row 6 is B's third)
    (FACE.replace("0.0010,B,-1,20,", "0.0010,B,-1,twenty,"), "B", "row 7, column p_in_mpa: 'twenty' is not a number"),
    (FACE.replace("0.0010,B", ",B"), "B", "row 7, column time_s: a value is required"),
    (FACE.replace("0.0010,B", "0.0005,B"), "B", "row 7, column time_s: 0.0005 repeats the previous 0.0005 "
                                                "(cylinder B)"),
])
def test_bad_face_logs_name_the_file_s_row(tmp_path, text, cylinder, message):
    path = write(tmp_path, text)
    with pytest.raises(DataError) as err:
        read_log(path, cylinder=cylinder)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value), str(err.value)


def test_the_sample_rate_of_a_log_without_metadata_is_its_step_s():
    """Without ``sample_rate_hz`` the rate comes from the median step: 2 kHz times made as
    k × 0.5 ms in floating point step by 0.5 ms ± an ulp (1999.99999999 Hz by division), and a
    count of samples taken from it (int(0.5 s × rate)) would come out one short: 2000 Hz."""
    from hydrapos.io.tables import Log

    for m in (4000, 200_000):
        log = Log("f.csv", np.arange(m) * 5e-4, np.zeros(m, np.int8), {})
        assert log.sample_rate == 2000.0 and int(0.5 * log.sample_rate) == 1000
    assert Log("f.csv", np.arange(10) * 1e-3, np.zeros(10, np.int8), {}, metadata={"sample_rate_hz": 999.5}).sample_rate == 999.5
