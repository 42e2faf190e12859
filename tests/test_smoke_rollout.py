from llpl.baselines.geometric import Stanley
from llpl.sim.rollout import rollout
from llpl.track import double_lane_change


def test_stanley_completes_the_double_lane_change_inside_the_lane(bmw):
    path = double_lane_change(speed=12.0, vehicle_width=bmw.width)
    result = rollout(path, bmw, Stanley(bmw))
    assert result.completed
    assert not result.metrics["dlc"]["left_lane"]
    assert result.metrics["dlc"]["lateral_max_abs"] < 0.6


def test_a_plant_that_leaves_its_domain_ends_the_run_as_lost_and_keeps_the_log(bmw):
    import numpy as np

    def blow_up(t, x, rng):  # a disturbance that makes the state non-finite after 1 s
        return x * np.nan if t > 1.0 else x

    path = double_lane_change(speed=12.0, vehicle_width=bmw.width)
    result = rollout(path, bmw, Stanley(bmw), disturbance=blow_up)
    assert not result.completed
    assert 0.9 < result.log["truth"]["t"][-1] < 1.2
    assert np.isfinite(result.log["truth"]["x"]).all()


def test_progress_rises_and_ends_full_also_when_the_drive_is_lost(bmw):
    import numpy as np

    path = double_lane_change(speed=12.0, vehicle_width=bmw.width)
    seen: list[float] = []
    rollout(path, bmw, Stanley(bmw), progress=seen.append)
    assert len(seen) > 3 and seen == sorted(seen) and seen[-1] == 1.0

    def blow_up(t, x, rng):
        return x * np.nan if t > 1.0 else x

    lost: list[float] = []
    rollout(path, bmw, Stanley(bmw), disturbance=blow_up, progress=lost.append)
    assert lost[-1] == 1.0  # the bar of a drive that ended is full, not stuck where the car was lost
