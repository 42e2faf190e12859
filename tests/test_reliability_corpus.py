"""The malformed-log corpus: every bad Parquet log and ROS bag is rejected naming file, field and row, or
repaired/reported explicitly; nothing crashes, hangs or passes silently. The whole corpus runs here (about
40 s measured on the shared 2-core machine, under the 60 s the default suite allows)."""

import pytest

from llpl.reliability.corpus import TOPICS, VEH, build_corpus, classify, run_case, run_corpus


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return run_corpus(tmp_path_factory.mktemp("corpus"))


def test_corpus_has_at_least_200_inputs_of_every_kind(corpus):
    assert corpus["generated"] >= 200 and corpus["tried"] == corpus["generated"]
    assert all(sum(v.values()) >= 25 for v in corpus["by_kind"].values())


def test_no_input_crashes_hangs_or_is_accepted_silently(corpus):
    assert corpus["crashes"] == 0 and corpus["hangs"] == 0, corpus["failures"]
    assert corpus["accepted_silently"] == 0 and corpus["rejected_unclearly"] == 0, corpus["failures"]
    assert corpus["rejected_clearly"] + corpus["repaired_or_reported"] == corpus["tried"]


def test_nan_rejections_name_the_field_and_the_row(corpus):
    nan = [o for o in corpus["outcomes"] if o["case"] == "nan-imu.accel_y-row500"][0]
    assert nan["result"] == "rejected"
    assert "nan-imu.accel_y-row500.parquet" in nan["message"] and "imu.accel_y, row 500" in nan["message"]


def test_the_good_inputs_the_corpus_mutates_read_cleanly(tmp_path):
    from llpl.data import read_log
    from llpl.data.importers import import_rosbag

    build_corpus(tmp_path)
    log = read_log(tmp_path / "good.parquet")
    assert log.meta["validation"]["warnings"] == [] and log.meta["validation"]["repairs"] == []
    for bag in ("ros2-good", "ros1-good.bag"):
        log = import_rosbag(tmp_path / bag, *TOPICS, vehicle_meta=VEH)
        assert len(log["imu"]["t"]) == 300 and log.meta["validation"]["warnings"] == []


def test_a_child_that_sleeps_past_the_limit_is_counted_as_a_hang(tmp_path, monkeypatch):
    import time

    from llpl.reliability import corpus as c

    case = c.Case("sleeper", "parquet", str(tmp_path / "x.parquet"), "reject")
    monkeypatch.setattr(c, "_read", lambda case: time.sleep(30))
    out = run_case(case, timeout=0.5)
    assert out.result == "hang" and out.seconds < 5


def test_classify_requires_file_field_and_row():
    from llpl.reliability.corpus import Case

    case = Case("x", "parquet", "/d/x.parquet", "reject", "imu.t", 3)
    assert (
        classify(case, ("error", "LogValidationError", True, "/d/x.parquet: imu.t, row 3: back"))[0]
        == "rejected"
    )
    assert classify(case, ("error", "LogValidationError", True, "/d/x.parquet: imu.t: back"))[0] == "unclear"
    # another row whose number begins with the same digits is not the row asked for
    assert classify(case, ("error", "LogValidationError", True, "/d/x.parquet: imu.t, row 30: back"))[0] == (
        "unclear"
    )
    assert classify(case, ("error", "KeyError", False, "'t'"))[0] == "crash"
    assert classify(case, ("ok", {"repairs": [], "warnings": [], "import_warnings": []}))[0] == "silent"


def test_a_report_case_passes_only_on_a_warning_about_its_own_field():
    """A good bag already warns about /steering: any warning had passed a 'report' case about /imu."""
    from llpl.reliability.corpus import Case

    case = Case("x", "ros2", "/d/bag", "report", "imu", None)
    good = ["/steering: no header stamps; record time used"]
    assert classify(case, ("ok", {"repairs": [], "warnings": [], "import_warnings": good}))[0] == "silent"
    ours = good + ["/imu: messages recorded out of header-stamp order; sorted by stamp"]
    assert classify(case, ("ok", {"repairs": [], "warnings": [], "import_warnings": ours}))[0] == "repaired"
