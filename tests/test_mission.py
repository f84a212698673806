"""The mission (what the controller is given) apart from the plant, and its disk cache."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from driftgate.mission import build as B
from driftgate.mission.config import BUILTINS, SettingsError, mission_with_overrides
from driftgate.simulator.scenario import apply_overrides, load_scenario


def test_a_scenario_gives_the_controller_its_mission_sections_only():
    sc = apply_overrides(load_scenario("figure8"), ["plant.mu=0.8", "plant.extra_latency_s=0.1",
                                                     "controller.brake=false", "track.laps=1"])
    mc = sc.mission()
    assert set(msgspec.structs.asdict(mc)) == {"name", "description", "track", "vehicle", "controller"}
    assert mc.track.laps == 1 and mc.controller.brake is False
    assert mc.controller.extra_latency_s == 0.0 and mc.controller.horizon_s == 0.20  # the plant's latency: unknown (ControllerConfig.horizon_s)
    # an experiment may match the controller to the plant openly (the latency sweep does)
    lat = apply_overrides(load_scenario("latency"), ["plant.extra_latency_s=0.12"]).mission()
    assert lat.controller.extra_latency_s == 0.12 and lat.controller.horizon_s == 0.12
    assert lat.controller.actuator_model == "ideal"
    with pytest.raises(SettingsError, match=r"plant\.mu"):
        mission_with_overrides("figure8", ["plant.mu=0.9"])


def test_the_cached_mission_equals_a_fresh_one_and_a_bad_cache_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("DRIFTGATE_CACHE_DIR", str(tmp_path))
    mc = BUILTINS["circle10"]
    fresh = B.build_mission(mc, cache=False)
    first = B.build_mission(mc)  # builds and stores
    (json_file,) = (tmp_path / "missions").glob("*.json")
    cached = B.build_mission(mc)  # loads
    for m in (first, cached):
        for k in B._ARRAYS:
            a, b = getattr(fresh.traj, k), getattr(m.traj, k)
            assert a.dtype == b.dtype and np.array_equal(a, b), k
        assert np.array_equal(fresh.traj.element_s, m.traj.element_s)
        assert m.equilibrium == fresh.equilibrium and m.traj.params == fresh.traj.params
        assert m.traj.elements == fresh.traj.elements and m.traj.segment_labels == fresh.traj.segment_labels
    # another configuration is another entry; a damaged entry is built afresh and replaced
    B.build_mission(msgspec.structs.replace(mc, track=msgspec.structs.replace(mc.track, laps=2)))
    assert len(list((tmp_path / "missions").glob("*.json"))) == 2
    json_file.write_text("{not json")
    again = B.build_mission(mc)
    assert np.array_equal(again.traj.x, fresh.traj.x)
    assert B.build_mission(mc).equilibrium == fresh.equilibrium
