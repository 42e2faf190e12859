"""`llpl train` with a user's own vehicle: the policy's output limit comes from the vehicle the logs were
recorded on (or --vehicle, which names a log made on another), a lineage is never overwritten after minutes
of training, and `llpl import` refuses a preset and explicit vehicle values together."""

from typer.testing import CliRunner

from llpl.cli import app
from llpl.data.logs import write_log
from llpl.policy.mlp import Policy
from llpl.sim.drivers import record_demonstration
from llpl.vehicle import load_vehicle


def _log(tmp_path, name, vehicle, steer_max):
    """30 s of the synthetic demonstration, its metadata saying it was recorded on `vehicle`."""
    log = record_demonstration(0.5, load_vehicle("bmw_320i"), seed=0)
    log.meta.update({"vehicle": vehicle, "steer_max": steer_max})
    fn = tmp_path / name
    write_log(log, fn)
    return fn


def _train(tmp_path, *args):
    out = tmp_path / "p.safetensors"
    r = CliRunner().invoke(app, ["train", *args, "--out", str(out), "--max-epochs", "2"], terminal_width=200)
    return r, out


def test_train_takes_the_steering_limit_of_the_vehicle_the_logs_were_recorded_on(tmp_path):
    mine = _log(tmp_path, "mine.parquet", "my_car", 0.6)
    r, out = _train(tmp_path, "--logs", str(mine))
    assert r.exit_code == 0, r.output
    policy = Policy.load(out)
    assert policy.steer_max == 0.6 and policy.meta["vehicle"] == "my_car"
    # --vehicle wins, and the log recorded on another vehicle is named
    r, out = _train(tmp_path, "--logs", str(mine), "--vehicle", "bmw_320i")
    assert r.exit_code == 0 and "was recorded on my_car" in " ".join(r.output.split())
    assert Policy.load(out).steer_max == 1.066


def test_train_refuses_logs_of_two_vehicles_without_vehicle(tmp_path):
    a, b = _log(tmp_path, "a.parquet", "my_car", 0.6), _log(tmp_path, "b.parquet", "bmw_320i", 1.066)
    r, out = _train(tmp_path, "--logs", str(a), "--logs", str(b))
    assert r.exit_code == 2 and "different vehicles" in r.output and "give --vehicle" in r.output
    assert not out.exists()


def test_train_onto_an_existing_store_fails_before_training(tmp_path):
    mine = _log(tmp_path, "mine.parquet", "my_car", 0.6)
    r, _ = _train(tmp_path, "--logs", str(mine), "--store", str(tmp_path / "st"))
    assert r.exit_code == 0, r.output
    (tmp_path / "p.safetensors").unlink()
    r, out = _train(tmp_path, "--logs", str(mine), "--store", str(tmp_path / "st"))
    assert r.exit_code == 2 and "already holds a lineage" in r.output
    assert "imitation on" not in r.output and not out.exists()  # nothing trained, nothing written


def test_train_onto_a_store_whose_start_was_cut_short_starts_it(tmp_path):
    """A store with its schema but no version (a crash before the first one was committed) is no lineage:
    `llpl train --store` had refused it as one, while everything else found "no policy yet"."""
    from llpl.learn.store import KnowledgeStore

    KnowledgeStore(tmp_path / "st", create=True).close()
    mine = _log(tmp_path, "mine.parquet", "my_car", 0.6)
    r, _ = _train(tmp_path, "--logs", str(mine), "--store", str(tmp_path / "st"))
    assert r.exit_code == 0 and "started knowledge store" in r.output, r.output


def test_train_checks_the_memory_fraction_before_training(tmp_path):
    mine = _log(tmp_path, "mine.parquet", "my_car", 0.6)
    r, out = _train(tmp_path, "--logs", str(mine), "--store", str(tmp_path / "st"), "--memory-fraction", "2")
    assert r.exit_code == 2 and "--memory-fraction must be in (0, 1]" in r.output, r.output
    assert "imitation on" not in r.output and not out.exists() and not (tmp_path / "st").exists()


def test_train_names_a_log_of_another_vehicle_with_the_same_steering_limit(tmp_path):
    """The note compared only steer_max: a log of another vehicle with the preset's limit went unnamed."""
    vanagon = _log(tmp_path, "van.parquet", "vw_vanagon", load_vehicle("bmw_320i").steer_max)
    r, _ = _train(tmp_path, "--logs", str(vanagon), "--vehicle", "bmw_320i")
    assert r.exit_code == 0 and "was recorded on vw_vanagon" in " ".join(r.output.split()), r.output
    mine = _log(tmp_path, "bmw.parquet", "bmw_320i", load_vehicle("bmw_320i").steer_max)
    r, _ = _train(tmp_path, "--logs", str(mine), "--vehicle", "bmw_320i")
    assert r.exit_code == 0 and "was recorded on" not in r.output, r.output


def test_train_repairs_exactly_duplicated_rows_only_when_asked(tmp_path):
    import numpy as np

    log = record_demonstration(0.5, load_vehicle("bmw_320i"), seed=0)
    imu = log.streams["imu"]
    log.streams["imu"] = {k: np.insert(v, 100, v[99]) for k, v in imu.items()}  # row 99 twice
    fn = tmp_path / "dup.parquet"
    write_log(log, fn)
    r, out = _train(tmp_path, "--logs", str(fn))
    flat = "".join(r.output.split())  # the console wraps long paths, also within a name
    assert r.exit_code == 2 and "imu.t,row100" in flat and "exactduplicate" in flat and not out.exists()
    r, out = _train(tmp_path, "--logs", str(fn), "--repair")
    flat = "".join(r.output.split())
    assert r.exit_code == 0 and "dup.parquet:imu:dropped1" in flat and out.exists(), r.output


def test_import_refuses_a_preset_with_explicit_vehicle_values(tmp_path):
    csv, mapping = tmp_path / "d.csv", tmp_path / "m.json"
    csv.write_text("t,yaw_rate\n0,0\n")
    mapping.write_text("{}")
    r = CliRunner().invoke(
        app, ["import", "csv", str(csv), "--mapping", str(mapping), "--out", str(tmp_path / "o.parquet"),
              "--vehicle", "bmw_320i", "--steer-max", "0.5"], terminal_width=200,
    )  # fmt: skip
    assert r.exit_code == 2 and "not both" in r.output and not (tmp_path / "o.parquet").exists()


def test_an_out_that_cannot_be_written_fails_before_the_work_and_errors_go_to_stderr(tmp_path):
    """--out a folder for a file (or a file for a folder) had failed with a traceback after the work; errors
    printed to stdout ended up in `llpl config > my.toml`."""
    folder = tmp_path / "a_folder"
    folder.mkdir()
    afile = tmp_path / "a_file"
    afile.write_text("x")
    runner = CliRunner()
    for argv, message in [
        (["train", "--logs", str(afile), "--out", str(folder)], "is a folder; give a file name"),
        (["demo-data", "--minutes", "0.1", "--out", str(folder)], "is a folder; give a file name"),
        (["simulate", "--track", "dlc", "--controller", "stanley", "--out", str(afile)], "is a file, not a"),
        (["reproduce", "--quick", "--out", str(afile / "sub")], "is a file"),
        (["config", str(tmp_path / "nothere.toml")], "no such config file"),
    ]:
        r = runner.invoke(app, argv)
        assert r.exit_code == 2 and message in " ".join(r.stderr.split()), (argv, r.output)
        assert "error" not in r.stdout and "Traceback" not in r.output


def test_train_refuses_logs_without_driving_and_says_why_a_short_log_gives_no_samples(tmp_path):
    """A log standing still had trained to "val RMSE 0.000 deg"; a log shorter than the feature window was
    said not to overlap."""
    import numpy as np

    log = record_demonstration(0.5, load_vehicle("bmw_320i"), seed=0)
    log.streams["speed"]["speed"] = np.zeros_like(log.streams["speed"]["speed"])
    write_log(log, tmp_path / "still.parquet")
    r, out = _train(tmp_path, "--logs", str(tmp_path / "still.parquet"))
    assert r.exit_code == 2 and "no driving to learn from" in " ".join(r.output.split()) and not out.exists()
    short = record_demonstration(0.5, load_vehicle("bmw_320i"), seed=0)
    for stream in short.streams.values():  # 0.2 s of every stream: less than the 0.3 s window
        keep = stream["t"] < stream["t"][0] + 0.2
        for k in stream:
            stream[k] = stream[k][keep]
    write_log(short, tmp_path / "short.parquet")
    r, out = _train(tmp_path, "--logs", str(tmp_path / "short.parquet"))
    flat = " ".join(r.output.split())
    assert r.exit_code == 2 and "for a whole feature window of 0.3 s (imu 0.19 s" in flat, flat
