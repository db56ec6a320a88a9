"""Hand-computed physics cases for DisasterSim (eqs 2-3, section 3.1.3, eq 9).

The expected numbers are computed here from the paper's formulas with the math module, independently of
disastervc.common.sim.physics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from disastervc.common.sim import DisasterSimEnv
from disastervc.common.sim.scene import scene_from_dict

C = 299_792_458.0
HOVER = [0, 0, 0]  # polar 0, azimuth 0, distance 0


def make_scene(pois, starts, obstacles=(), workzone=(1000, 1000, 200), **params):
    return scene_from_dict({
        "format": "disastervc-scene/1", "name": "case", "workzone_m": list(workzone),
        "obstacles": [{"min_m": lo, "max_m": hi} for lo, hi in obstacles],
        "pois": [{"position_m": list(p), "data_mbit": d} for p, d in pois],
        "uv_start_m": [list(s) for s in starts], "params": params,
    })


def hand_snr_db(distance_m, elevation_deg, f=2.4e9):
    loss = (20 * math.log10(4 * math.pi * f * distance_m / C) + 21.0
            + (0.1 - 21.0) / (1 + 39.79 * math.exp(-0.43 * elevation_deg)))
    return 20.0 - loss + 70.0


def hand_rate_mbit_s(snr):
    return 20e6 * math.log2(1 + 10 ** (snr / 10)) / 1e6


def test_hovering_over_a_poi_collects_at_the_hand_computed_rate():
    # 40 m straight above: elevation 90 degrees, the LoS end of eq 2. 10^5 Mbit so the rate binds.
    env = DisasterSimEnv(make_scene([((300, 300, 0), 1e5)], [(300, 300, 40)]))
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(HOVER * 1)
    snr = hand_snr_db(40.0, 90.0)
    assert snr > 15.0
    expected = hand_rate_mbit_s(snr) * 20.0  # one PoI served for the whole 20 s slot
    assert info["collected_mbit"] == pytest.approx(expected, rel=1e-9)
    assert info["dropped_mbit"] == 0.0
    assert info["energy_kj"] == pytest.approx(0.025 * 20)
    # eq 9 with one UV, no drops, kappa_t = 1 for a single PoI: d / e
    assert reward == pytest.approx(expected / 0.5, rel=1e-9)
    assert info["reward_penalty"] == 0.0
    assert not terminated and not truncated


FIRST_READING = {"service_radius_m": 1e4}  # beyond the workzone's diagonal: the nearest PoIs wherever they are


def hand_los_range_m(snr0_db):
    """Where a PoI straight below (90 degrees) reaches snr0: solve hand_snr_db(l, 90) = snr0 for l."""
    excess_90 = 21.0 + (0.1 - 21.0) / (1 + 39.79 * math.exp(-0.43 * 90.0))
    return C / (4 * math.pi * 2.4e9) * 10 ** ((20.0 + 70.0 - snr0_db - excess_90) / 20)


@pytest.mark.parametrize(("snr0_db", "radius_m"), [(13.0, 69.57), (15.0, 55.26), (17.0, 43.89)])
def test_the_default_radius_is_the_los_range_at_snr0(snr0_db, radius_m):
    params = make_scene([((300, 300, 0), 10.0)], [(300, 300, 40)], snr0_db=snr0_db).sim_params()
    assert params.service_radius_m is None
    assert params.resolved_service_radius_m == pytest.approx(hand_los_range_m(snr0_db), rel=1e-12)
    assert params.resolved_service_radius_m == pytest.approx(radius_m, abs=0.01)
    assert hand_snr_db(params.resolved_service_radius_m, 90.0) == pytest.approx(snr0_db, abs=1e-9)


def test_a_poi_50_m_below_is_collected_and_one_60_m_below_is_neither_collected_nor_dropped():
    env = DisasterSimEnv(make_scene([((300, 300, 0), 1e5), ((600, 600, 0), 1e5)],
                                    [(300, 300, 50), (600, 600, 60)]))
    env.reset(seed=0)
    *_, info = env.step(HOVER * 2)
    assert info["uv_collected_mbit"][0] == pytest.approx(hand_rate_mbit_s(hand_snr_db(50.0, 90.0)) * 20.0,
                                                         rel=1e-9)
    assert info["uv_dropped_mbit"].tolist() == [0.0, 0.0]
    assert info["uv_collected_mbit"][1] == 0.0  # 60 m > 55.3 m: outside the serviced set
    assert env.core.poi_remaining_mbit[0, 1] == 1e5 and env.core.poi_dropped_mbit[0, 1] == 0.0


def test_a_poi_30_m_away_at_the_uvs_height_is_in_range_and_dropped_for_its_low_elevation():
    env = DisasterSimEnv(make_scene([((330, 300, 40), 1e5)], [(300, 300, 40)]))
    env.reset(seed=0)
    *_, info = env.step(HOVER)
    snr = hand_snr_db(30.0, 0.0)  # elevation 0: the NLoS end of eq 2
    assert snr < 15.0
    assert info["collected_mbit"] == 0.0
    assert info["dropped_mbit"] == pytest.approx(hand_rate_mbit_s(snr) * 20.0, rel=1e-9)


def test_the_round_robin_share_divides_by_the_pois_in_range_only():
    # two PoIs within the radius, one 45 m further out: each in-range PoI gets half the slot
    pois = [((300, 300, 0), 1e5), ((310, 300, 0), 1e5), ((300, 360, 0), 1e5)]
    env = DisasterSimEnv(make_scene(pois, [(305, 300, 30)]))
    env.reset(seed=0)
    *_, info = env.step(HOVER)
    snr = hand_snr_db(math.hypot(5, 30), math.degrees(math.atan2(30, 5)))
    assert math.dist((305, 300, 30), (300, 360, 0)) > hand_los_range_m(15.0)
    assert info["collected_mbit"] == pytest.approx(2 * hand_rate_mbit_s(snr) * 10.0, rel=1e-9)
    assert info["dropped_mbit"] == 0.0 and env.core.poi_remaining_mbit[0, 2] == 1e5


def test_an_explicit_radius_replaces_the_los_range():
    pois = [((300, 300, 0), 1e5)]
    wide = DisasterSimEnv(make_scene(pois, [(300, 300, 60)], service_radius_m=61.0))
    narrow = DisasterSimEnv(make_scene(pois, [(300, 300, 60)], service_radius_m=59.0))
    for env in (wide, narrow):
        env.reset(seed=0)
    # 60 m below is past the LoS range: inside a 61 m radius its upload is dropped, outside 59 m ignored
    wide_info, narrow_info = wide.step(HOVER)[-1], narrow.step(HOVER)[-1]
    assert wide_info["collected_mbit"] == 0.0 and narrow_info["collected_mbit"] == 0.0
    assert wide_info["dropped_mbit"] == pytest.approx(hand_rate_mbit_s(hand_snr_db(60.0, 90.0)) * 20.0,
                                                      rel=1e-9)
    assert narrow_info["dropped_mbit"] == 0.0


def test_a_link_below_threshold_drops_what_it_would_have_sent():
    # First reading: 400 m away, low elevation: far below 15 dB but the rate is not zero.
    env = DisasterSimEnv(make_scene([((700, 300, 0), 1e5)], [(300, 300, 20)], **FIRST_READING))
    env.reset(seed=0)
    _, reward, *_, info = env.step(HOVER)
    distance = math.hypot(400, 20)
    snr = hand_snr_db(distance, math.degrees(math.atan2(20, 400)))
    assert snr < 15.0
    assert info["collected_mbit"] == 0.0
    assert info["dropped_mbit"] == pytest.approx(hand_rate_mbit_s(snr) * 20.0, rel=1e-9)
    assert info["sigma"] == 1.0 and info["kappa"] == 0.0 and info["xi"] == 0.0
    assert reward == 0.0
    # the failed upload is counted as dropped, but the PoI keeps its data for a better link later
    assert env.core.poi_remaining_mbit[0, 0] == 1e5
    *_, info = env.step(HOVER)
    assert info["dropped_mbit"] == pytest.approx(2 * hand_rate_mbit_s(snr) * 20.0, rel=1e-9)


def test_dropped_data_can_still_be_collected_from_closer():
    env = DisasterSimEnv(make_scene([((700, 300, 0), 10.0)], [(600, 300, 20)], **FIRST_READING))
    env.reset(seed=0)
    *_, info = env.step(HOVER)  # 100 m away at a low angle: everything it would send is lost
    assert info["dropped_mbit"] == pytest.approx(10.0) and info["collected_mbit"] == 0.0
    *_, info = env.step([2, 4, 4])  # fly 100 m along +x to hover 20 m above it
    assert info["collected_mbit"] == pytest.approx(10.0)
    assert info["zeta"] == pytest.approx(1.0)
    assert info["sigma"] == pytest.approx(0.5)  # eq 5: dropped / (collected + dropped)


def test_a_slanted_link_uses_the_elevation_in_degrees():
    # 30 m horizontal, 30 m up: 45 degrees, where the sigmoid of eq 2 is far from both ends.
    env = DisasterSimEnv(make_scene([((300, 300, 10), 1e5)], [(330, 300, 40)], snr0_db=0.0))
    env.reset(seed=0)
    *_, info = env.step(HOVER)
    snr = hand_snr_db(math.hypot(30, 30), 45.0)
    los_term = (0.1 - 21.0) / (1 + 39.79 * math.exp(-0.43 * 45.0))
    assert -21.0 < los_term < -20.0  # the LoS term is doing work, not saturated to either psi
    assert info["collected_mbit"] == pytest.approx(hand_rate_mbit_s(snr) * 20.0, rel=1e-9)


def test_round_robin_splits_the_collection_time_between_the_serviced_pois():
    pois = [((300, 300, 0), 1e5), ((310, 300, 0), 1e5), ((900, 900, 0), 1e5)]
    env = DisasterSimEnv(make_scene(pois, [(305, 300, 30)], n_serviced=2))
    env.reset(seed=0)
    *_, info = env.step(HOVER)
    snr = hand_snr_db(math.hypot(5, 30), math.degrees(math.atan2(30, 5)))
    # two nearest served for 10 s each, symmetric; the far PoI is not served at all
    assert info["collected_mbit"] == pytest.approx(2 * hand_rate_mbit_s(snr) * 10.0, rel=1e-9)
    assert env.core.poi_remaining_mbit[0, 2] == 1e5


def test_a_move_then_collect_slot_pays_flight_and_collection_energy():
    env = DisasterSimEnv(make_scene([((900, 900, 0), 10.0)], [(300, 300, 100)]))
    env.reset(seed=0)
    # polar index 2 = 90 degrees (horizontal), azimuth index 4 = 0 rad (+x), distance index 4 = 100 m
    *_, info = env.step([2, 4, 4])
    np.testing.assert_allclose(info["uv_position_m"][0], [400, 300, 100], atol=1e-9)
    tau_c = 20.0 - 100.0 / 20.0
    assert info["energy_kj"] == pytest.approx(0.075 * 100 + 0.025 * tau_c)


def test_a_move_through_an_obstacle_is_refused_and_penalised():
    box = ([350, 250, 0], [380, 350, 150])
    env = DisasterSimEnv(make_scene([((900, 900, 0), 10.0)], [(300, 300, 100)], obstacles=[box], penalty=1.0))
    env.reset(seed=0)
    _, reward, *_, info = env.step([2, 4, 4])  # +x by 100 m crosses the box
    np.testing.assert_allclose(info["uv_position_m"][0], [300, 300, 100])
    assert info["uv_blocked"][0]
    assert info["energy_kj"] == pytest.approx(0.025 * 20.0)  # no flight energy, collects the whole slot
    assert info["reward_penalty"] == 1.0
    assert reward == pytest.approx(info["reward_efficiency"] - 1.0)


def test_flying_along_a_wall_face_is_allowed():
    box = ([350, 250, 0], [380, 350, 150])
    env = DisasterSimEnv(make_scene([((900, 900, 0), 10.0)], [(300, 250, 100)], obstacles=[box]))
    env.reset(seed=0)
    *_, info = env.step([2, 4, 4])  # along y = 250, the box's face
    assert not info["uv_blocked"][0]
    np.testing.assert_allclose(info["uv_position_m"][0], [400, 250, 100], atol=1e-9)


def test_a_move_past_the_workzone_edge_is_refused():
    env = DisasterSimEnv(make_scene([((500, 500, 0), 10.0)], [(950, 500, 100)], penalty=1.0))
    env.reset(seed=0)
    *_, info = env.step([2, 4, 4])  # x would be 1050
    assert info["uv_blocked"][0] and info["reward_penalty"] == 1.0
    np.testing.assert_allclose(info["uv_position_m"][0], [950, 500, 100])
    *_, info = env.step([0, 0, 4])  # straight up 100 m from z = 100 reaches z = 200: the closed edge
    assert not info["uv_blocked"][0]


def test_a_uv_that_cannot_pay_is_depleted_penalised_once_and_ends_the_episode():
    # e0 0.9 kJ pays one hover slot (0.5 kJ) but not a second.
    env = DisasterSimEnv(make_scene([((300, 300, 0), 1e5)], [(300, 300, 40)], e0_kj=0.9, penalty=1.0))
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(HOVER)
    first_collected = info["collected_mbit"]
    assert first_collected > 0 and not terminated
    _, reward, terminated, truncated, info = env.step(HOVER)
    assert info["uv_newly_depleted"][0] and terminated and not truncated
    assert info["collected_mbit"] == first_collected  # nothing more collected
    assert info["energy_kj"] == pytest.approx(0.5)  # the refused slot is not paid
    assert reward == pytest.approx(-1.0)


def test_two_uvs_sharing_a_poi_never_take_more_than_it_holds():
    env = DisasterSimEnv(make_scene([((300, 300, 0), 10.0)], [(300, 300, 30), (300, 300, 30)]))
    env.reset(seed=0)
    _, reward, *_, info = env.step(HOVER * 2)
    assert info["uv_collected_mbit"][0] == pytest.approx(10.0)  # UV 0 is served first and empties it
    assert info["uv_collected_mbit"][1] == 0.0
    assert env.core.poi_remaining_mbit[0, 0] == 0.0
    # eq 9: mean over UVs, UV 1 moved no data and adds 0; kappa_t = 1
    assert reward == pytest.approx((10.0 / 0.5 + 0.0) / 2)


def test_truncation_after_t_slots():
    env = DisasterSimEnv(make_scene([((300, 300, 0), 10.0)], [(500, 500, 100)], T=3))
    env.reset(seed=0)
    ends = [env.step(HOVER)[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]


def test_jain_fairness_and_efficiency_on_a_hand_made_split():
    # Two PoIs of 10 Mbit; hover above the first only: fractions (1, 0) -> kappa = 1 / 2.
    env = DisasterSimEnv(make_scene([((300, 300, 0), 10.0), ((800, 800, 0), 10.0)], [(300, 300, 30)],
                                    n_serviced=1))
    env.reset(seed=0)
    *_, info = env.step(HOVER)
    assert info["zeta"] == pytest.approx(0.5)
    assert info["kappa"] == pytest.approx(0.5)
    assert info["xi"] == pytest.approx(0.5 * 20.0 / 0.5 * 1.0 * 0.5)  # eq 7


def test_long_random_episodes_conserve_data_and_keep_metric_identities():
    env = DisasterSimEnv("city-earthquake", T=150, penalty=0.5)
    env.action_space.seed(3)
    env.reset(seed=3)
    initial = env.scene.poi_data_mbit
    total_energy = 0.0
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        total_energy += info["uv_slot_energy_kj"].sum()
        core = env.core
        np.testing.assert_allclose(core.poi_remaining_mbit[0] + core.poi_collected_mbit[0], initial,
                                   rtol=1e-12, atol=1e-9)
        assert np.all(core.poi_dropped_mbit[0] >= 0)
        assert np.all(core.poi_remaining_mbit[0] >= 0)
        assert reward == pytest.approx(info["reward_efficiency"] - info["reward_penalty"])
        done = terminated or truncated
    assert info["zeta"] == pytest.approx(info["collected_mbit"] / initial.sum())
    moved = info["collected_mbit"] + info["dropped_mbit"]
    assert info["sigma"] == pytest.approx(info["dropped_mbit"] / moved if moved else 0.0)
    assert info["energy_kj"] == pytest.approx(total_energy)
    assert info["energy_kj"] == pytest.approx(info["uv_energy_used_kj"].sum())
    np.testing.assert_allclose(info["uv_energy_used_kj"] + info["uv_energy_remaining_kj"], env.params.e0_kj)
    assert info["xi"] == pytest.approx(info["zeta"] * initial.sum() * (1 - info["sigma"]) * info["kappa"]
                                       / info["energy_kj"])
    assert 0.0 <= info["kappa"] <= 1.0
