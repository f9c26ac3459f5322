"""Robot models: paper hardware figures, derived defaults, validated overrides, pure imports."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from protocol.models import MODELS, ModelError, get_model, with_overrides


def test_paper_hardware_figures():
    b, w = MODELS["burger"], MODELS["waffle"]
    assert (b.kind, b.order, b.v_max_mps, b.yaw_rate_max_rps) == ("diff", 2, 0.22, 2.84)
    assert (w.kind, w.order, w.v_max_mps, w.yaw_rate_max_rps) == ("diff", 2, 0.26, 1.82)
    # Collision disc = circumscribed circle of the footprint.
    assert b.radius_m == pytest.approx(0.5 * math.hypot(0.138, 0.178), abs=1e-4)
    assert w.radius_m == pytest.approx(0.5 * math.hypot(0.281, 0.306), abs=1e-4)
    for m in (b, w):
        assert len(m.size) == 3 and m.j_max_mps3 is None
        assert (m.lidar.n_rays, m.lidar.range_min_m, m.lidar.range_max_m, m.lidar.rate_hz) == (
            360,
            0.12,
            3.5,
            5.0,
        )
    for name, r in (("firefly", 0.3), ("neo", 0.4)):
        m = MODELS[name]
        assert (m.kind, m.order, m.radius_m, len(m.size)) == ("aerial", 4, r, 2)
        assert m.j_max_mps3 > 0 and 0.1 <= m.attitude_tau_s <= 0.2
        assert m.lidar.range_max_m == 5.0
    d = MODELS["disc"]
    assert (d.kind, d.order, d.radius_m, d.v_max_mps, d.a_max_mps2, d.size) == (
        "holonomic",
        2,
        0.2,
        1.0,
        2.0,
        (0.2,),
    )
    assert (d.lidar.n_rays, d.lidar.range_max_m, d.lidar.rate_hz) == (360, 5.0, 10.0)


def test_goal_tolerance_is_half_the_radius_at_least_10_cm():
    for m in MODELS.values():
        assert m.goal_tol_m == pytest.approx(max(0.1, m.radius_m / 2))
    assert MODELS["neo"].goal_tol_m == pytest.approx(0.2)
    assert MODELS["burger"].goal_tol_m == pytest.approx(0.1)


def test_lidar_ray_period():
    assert MODELS["burger"].lidar.ray_dt_s == pytest.approx(1 / (5 * 360))


def test_overrides_apply_and_leave_the_builtin_alone():
    base = get_model("burger")
    m = with_overrides(
        base,
        {
            "v_max_mps": 0.1,
            "lidar": {"n_rays": 90, "rate_hz": 2},
            "gains": {"kx": 1.0},
            "size": [0.2, 0.2, 0.2],
        },
    )
    assert (m.v_max_mps, m.lidar.n_rays, m.lidar.rate_hz, m.gains.kx) == (0.1, 90, 2.0, 1.0)
    assert m.lidar.range_max_m == base.lidar.range_max_m and m.size == (0.2, 0.2, 0.2)
    assert MODELS["burger"].v_max_mps == 0.22


@pytest.mark.parametrize(
    "overrides,field",
    [
        ({"v_maxx": 1.0}, "v_maxx"),
        ({"v_max_mps": -1.0}, "v_max_mps"),
        ({"v_max_mps": "fast"}, "v_max_mps"),
        ({"radius_m": 0}, "radius_m"),
        ({"j_max_mps3": 3.0}, "j_max_mps3"),  # burger is 2nd order
        ({"lidar": {"n_rays": 0}}, "lidar.n_rays"),
        ({"lidar": {"beams": 10}}, "lidar.beams"),
        ({"lidar": {"range_min_m": 9.0}}, "lidar.range_min_m"),
        ({"lidar": 5}, "lidar"),
        ({"size": [1, 2, 3, 4]}, "size"),
        ({"gains": {"kz": 1.0}}, "gains.kz"),
    ],
)
def test_bad_overrides_name_the_field(overrides, field):
    with pytest.raises(ModelError) as e:
        with_overrides(get_model("burger"), overrides)
    assert e.value.field == field and e.value.expected


def test_unknown_model_lists_the_choices():
    with pytest.raises(ModelError) as e:
        get_model("tank")
    assert e.value.expected == "one of burger, waffle, firefly, neo, disc"


def test_scenario_and_models_import_neither_pymunk_nor_zenoh():
    code = (
        "import sys, protocol.scenario, protocol.models, drho_world.sim.control; "
        "bad = [m for m in ('pymunk', 'zenoh') if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
