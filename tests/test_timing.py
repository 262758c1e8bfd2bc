"""The phase timer: off it records nothing; on, nested phases are charged their own time and the parent only the
rest, so the shares of a run add up to its timed wall time."""
import time

from lgs_mi.timing import PhaseTimer


def test_timer_off_records_nothing():
    t = PhaseTimer()
    with t.phase("a"):
        time.sleep(0.01)
    assert t.seconds == {} and t.summary() == {}


def test_nested_phases_count_their_own_time():
    t = PhaseTimer()
    t.enabled = True
    t0 = time.perf_counter()
    for _ in range(2):
        with t.phase("step"):
            time.sleep(0.02)
            with t.phase("trace"):
                time.sleep(0.05)
    wall = time.perf_counter() - t0
    s = t.summary()
    assert set(s) == {"step", "step/trace"}
    assert s["step/trace"]["calls"] == 2 and s["step"]["calls"] == 2
    assert 0.09 < s["step/trace"]["seconds"] < 0.2
    assert 0.03 < s["step"]["seconds"] < 0.09          # the parent's own 2 × 20 ms, not the children's
    assert abs(sum(v["seconds"] for v in s.values()) - wall) < 0.02
    assert abs(sum(v["share"] for v in s.values()) - 1) < 1e-9
    t.reset()
    assert t.seconds == {}
