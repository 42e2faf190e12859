from llpl.baselines.geometric import Stanley
from llpl.sim.rollout import rollout
from llpl.track import double_lane_change


def test_stanley_completes_the_double_lane_change_inside_the_lane(bmw):
    path = double_lane_change(speed=12.0, vehicle_width=bmw.width)
    result = rollout(path, bmw, Stanley(bmw))
    assert result.completed
    assert not result.metrics["dlc"]["left_lane"]
    assert result.metrics["dlc"]["lateral_max_abs"] < 0.6
