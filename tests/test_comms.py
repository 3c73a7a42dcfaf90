"""The link-budget radio (twin/comms.py) against the figures it cites, and its interface contract."""

import numpy as np
import pytest

from twin.comms import Comms, dbpsk_packet_success, fspl_db, knife_edge_loss_db
from twin.config import load_scenario
from twin.terrain import build_map

FLAT = {"map.terrain_relief_m": 0.0, "map.obstacles": [], "map.border_shape": "straight"}


def make(name="normal", **overrides) -> Comms:
    sc = load_scenario(name, **overrides)
    return Comms(sc.comms, build_map(sc.map))


def flat(**overrides) -> Comms:
    return make(**{**FLAT, **overrides})


def ridge(points, height_m, radius_m=5.0) -> dict:
    return {"kind": "ridge", "points": points, "radius_m": radius_m, "height_m": height_m}


def pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    return np.array([a], dtype=float), np.array([b], dtype=float)


def lee_knife_edge_db(nu: float) -> float:
    """Lee's large-nu approximation of the knife-edge loss, 20 log10(nu / 0.225) (Rappaport eq. 4.61e)."""
    return 20.0 * np.log10(nu / 0.225)


def test_free_space_loss_at_one_metre_is_40_05_db_at_2_4_ghz():
    assert fspl_db(1.0, 2.4e9) == pytest.approx(40.05, abs=0.01)
    c = flat()
    assert c.path_loss_db(1.0) == pytest.approx(40.05, abs=0.01)
    assert c.path_loss_db(100.0) - c.path_loss_db(10.0) == pytest.approx(20.1, abs=1e-9)  # n = 2.01


def test_calibrated_eirps_are_the_documented_ones():
    c = flat()
    assert c.noise_dbm == pytest.approx(-94.0, abs=0.05)
    assert c.drone_eirp_dbm == pytest.approx(13.0, abs=0.1)
    assert c.base_eirp_dbm == pytest.approx(30.6, abs=0.1)


def test_dbpsk_bit_error_rate_at_10_db_is_proakis_value():
    # DBPSK: Pb = 0.5 exp(-Eb/N0); at Eb/N0 = 10 dB, 2.27e-5
    assert 1.0 - dbpsk_packet_success(10.0, 1) == pytest.approx(2.27e-5, rel=0.01)


def test_median_range_between_drones_at_80_m_is_radio_range():
    c = flat()
    d = np.linspace(400.0, 1600.0, 1201)
    a = np.column_stack([np.full_like(d, 1000.0), np.full_like(d, 500.0), np.full_like(d, 80.0)])
    b = a + np.column_stack([d, np.zeros_like(d), np.zeros_like(d)])
    p = c.success_prob(a, b) / (1.0 - c.cfg.base_drop_prob)
    assert np.all(np.diff(p) <= 0)
    d50 = d[np.argmin(np.abs(p - 0.5))]
    assert d50 == pytest.approx(c.cfg.radio_range_m, rel=0.02)
    assert c.median_range_m(80.0) == pytest.approx(800.0, rel=0.02)


def test_ground_in_the_fresnel_zone_shortens_the_range_of_very_low_drones():
    c = flat()
    r0, r2, r10 = c.median_range_m(0.0), c.median_range_m(2.0), c.median_range_m(10.0)
    # on the ground the path grazes: 6 dB, which halves the range at n = 2.01
    assert r0 == pytest.approx(800.0 / 10 ** (6.03 / 20.1), rel=0.01)
    assert r0 < r2 < r10 == pytest.approx(800.0)
    # the sampled path sees the same: success halves at that range
    a, b = pair([1000.0, 500.0, 2.0], [1000.0 + r2, 500.0, 2.0])
    assert c.success_prob(a, b)[0] / (1.0 - c.cfg.base_drop_prob) == pytest.approx(0.5, abs=0.01)


def test_knife_edge_formula_against_itu_and_lee():
    assert knife_edge_loss_db(0.0) == pytest.approx(6.0, abs=0.1)  # ITU-R P.526: 6 dB at grazing
    assert knife_edge_loss_db(-0.78) == pytest.approx(0.0, abs=0.01)
    assert knife_edge_loss_db(-2.0) == 0.0
    for nu in (3.0, 5.0, 10.0):
        assert knife_edge_loss_db(nu) == pytest.approx(lee_knife_edge_db(nu), abs=0.3)


def test_a_ridge_exactly_grazing_the_line_costs_6_db():
    # drones at 80 m, 800 m apart; a 5-m-wide ridge across the middle, its top at 80 m: nu = 0
    c = flat(**{"map.obstacles": [ridge([[1400.0, 300.0], [1400.0, 700.0]], 80.0)]})
    a, b = pair([1000.0, 500.0, 80.0], [1800.0, 500.0, 80.0])
    assert c.obstruction_loss_db(a, b)[0] == pytest.approx(6.0, abs=0.1)
    # off-centre and between ground samples: a ridge is still found where the path crosses it
    c = flat(**{"map.obstacles": [ridge([[1111.0, 300.0], [1111.0, 700.0]], 80.0)]})
    assert c.obstruction_loss_db(a, b)[0] == pytest.approx(6.0, abs=0.1)


def test_a_ridge_20_m_above_the_line_cuts_the_link():
    clear = flat()
    c = flat(**{"map.obstacles": [ridge([[1300.0, 300.0], [1300.0, 700.0]], 50.0)]})
    a, b = pair([1000.0, 500.0, 30.0], [1600.0, 500.0, 30.0])
    nu = 20.0 * np.sqrt(2.0 * 600.0 / (c.wavelength_m * 300.0 * 300.0))
    assert c.obstruction_loss_db(a, b)[0] == pytest.approx(lee_knife_edge_db(nu), abs=0.3)
    assert clear.success_prob(a, b)[0] > 0.95
    assert c.success_prob(a, b)[0] < 0.01
    # the ridge ends (radius 5 m): a path passing 20 m beyond the end is clear
    a2, b2 = pair([1000.0, 720.0, 30.0], [1600.0, 720.0, 30.0])
    assert c.obstruction_loss_db(a2, b2)[0] == 0.0


def test_altitude_matters_across_the_normal_maps_ridge():
    c = make()
    m = c.map
    mid, u = np.array([4100.0, 725.0]), np.array([-150.0, 400.0]) / np.hypot(150.0, 400.0)

    def p(half_m, agl_m):
        xy = np.stack([mid - half_m * u, mid + half_m * u])
        z = m.elevation_at(xy) + agl_m
        return c.success_prob(np.array([[*xy[0], z[0]]]), np.array([[*xy[1], z[1]]]))[0]

    assert p(400.0, 30.0) < 1e-3  # 800 m apart, 30 m up: the 45-m ridge is in the way
    assert p(400.0, 150.0) > 0.45  # 150 m up: a clear path at the median range
    assert p(300.0, 30.0) < 1e-3
    assert p(300.0, 150.0) > 0.95


def test_low_drones_behind_the_ridge_are_not_in_range_high_ones_are():
    c = make()
    mid, u = np.array([4100.0, 725.0]), np.array([-150.0, 400.0]) / np.hypot(150.0, 400.0)
    xy = np.stack([mid - 300.0 * u, mid + 300.0 * u])
    on = np.ones(2, dtype=bool)
    rng = np.random.default_rng(0)
    for agl, expect in ((30.0, False), (150.0, True)):
        alt = c.map.elevation_at(xy) + agl
        heard = 0
        for _ in range(50):
            nbr, in_range = c.links(xy, alt, on, on, rng)
            assert np.all(in_range == expect)
            heard += int((nbr >= 0).sum())
        # 150 m: 2.5 dB above the PER-0.5 threshold; with 3 dB shadowing about 80 % of the packets arrive
        assert (60 < heard < 95) if expect else (heard == 0)


def test_a_jammer_near_the_receiver_lowers_success_with_its_power():
    a, b = pair([1400.0, 500.0, 80.0], [1100.0, 500.0, 80.0])  # 300 m link, receiver 100 m from the jammer
    clear = flat().success_prob(a, b)[0]
    eirps = np.arange(-30.0, 21.0, 1.0)
    ps = np.array([
        flat(**{"map.jamming": [{"center": [1000.0, 500.0], "radius_m": 300.0, "eirp_dbm": e}]}).success_prob(a, b)[0]
        for e in eirps
    ])
    assert ps[0] == pytest.approx(clear, abs=1e-6)
    assert np.all(np.diff(ps) <= 0)
    assert np.all(np.diff(ps[(ps > 1e-3) & (ps < 0.97)]) < 0)  # strictly, across the transition
    assert ps[eirps == 20.0][0] < 1e-9  # the 20 dBm default: this link is dead


def test_command_link_is_calibrated_to_command_range():
    c = flat(**{"map.length_m": 8000.0, "map.bases": [{"position": [500.0, 500.0]}], "comms.shadowing_std_db": 0.0})
    n = 4000
    xy = np.tile([500.0 + c.cfg.command_range_m, 500.0], (n, 1))
    ok = c.command_link(xy, np.full(n, 80.0), np.ones(n, dtype=bool), np.random.default_rng(1))
    assert ok.mean() == pytest.approx(0.5 * (1.0 - c.cfg.base_drop_prob), abs=0.03)


def test_orders_come_from_the_best_base_not_only_the_nearest():
    wall = ridge([[800.0, 300.0], [800.0, 700.0]], 100.0)
    one = flat(**{"map.obstacles": [wall], "map.bases": [{"position": [500.0, 500.0]}]})
    two = flat(**{"map.obstacles": [wall], "map.bases": [{"position": [500.0, 500.0]}, {"position": [4500.0, 500.0]}]})
    xy, alt, alive = np.array([[1000.0, 500.0]]), np.array([10.0]), np.ones(1, dtype=bool)
    rng = np.random.default_rng(2)
    got_one = sum(one.command_link(xy, alt, alive, rng)[0] for _ in range(100))
    got_two = sum(two.command_link(xy, alt, alive, rng)[0] for _ in range(100))
    assert got_one == 0
    assert got_two > 80


def swarm(n=40, seed=0):
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(1500.0, 2500.0, n), rng.uniform(200.0, 800.0, n)])
    return xy, rng.uniform(40.0, 120.0, n)


def test_same_seed_same_links_and_draws_independent_of_state():
    c = make()
    xy, alt = swarm()
    on = np.ones(len(xy), dtype=bool)
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    n1, i1 = c.links(xy, alt, on, on, r1)
    n2, i2 = c.links(xy, alt, on, on, r2)
    assert np.array_equal(n1, n2) and np.array_equal(i1, i2)
    assert np.array_equal(c.command_link(xy, alt, on, r1), c.command_link(xy, alt, on, r2))
    # how many numbers are drawn depends on the shapes only: positions and masks do not shift the stream
    r3 = np.random.default_rng(5)
    some = on.copy()
    some[::3] = False
    c.links(xy * 0.5, alt + 30.0, some, some, r3)
    c.command_link(xy * 0.5, alt + 30.0, some, r3)
    assert r3.random() == r1.random()


def test_worlds_batched_get_the_links_and_orders_each_gets_alone():
    """links_batch / commands over three worlds (rows world-major, each with its own stream, one with no
    broadcaster and one with nobody alive) give each world exactly what links / command_link give it alone."""
    c = make("adversarial")  # jamming zones: the jammers' paths are in the batched budget call too
    worlds = [swarm(seed=s) for s in (1, 2, 3)]
    alive = [np.ones(40, dtype=bool), np.ones(40, dtype=bool), np.zeros(40, dtype=bool)]
    talking = [alive[0] & (np.arange(40) % 3 > 0), np.zeros(40, dtype=bool), alive[2]]
    alive[0][::7] = False
    cat = [np.concatenate(x) for x in ([w[0] for w in worlds], [w[1] for w in worlds], alive, talking)]
    rngs = [np.random.default_rng(10 + k) for k in range(3)]
    nbr, in_range, terms = c.links_batch(*cat, rngs)
    ok = c.commands(cat[2], rngs, terms)
    assert (nbr[:40] >= 0).sum() > 40 and (nbr[40:] == -1).all()  # world 0 hears plenty, the others nothing
    for k, (xy, alt) in enumerate(worlds):
        rng, r = np.random.default_rng(10 + k), slice(40 * k, 40 * (k + 1))
        n1, i1 = c.links(xy, alt, alive[k], talking[k], rng)
        np.testing.assert_array_equal(nbr[r], n1)
        np.testing.assert_array_equal(in_range[r], i1)
        np.testing.assert_array_equal(ok[r], c.command_link(xy, alt, alive[k], rng))
        assert rng.random() == rngs[k].random()  # the same draws, in the same order


def test_no_drone_hears_itself_at_most_k_nearest_first():
    c = make()
    xy, alt = swarm(60)
    on = np.ones(len(xy), dtype=bool)
    k = c.cfg.max_messages_per_step
    nbr, in_range = c.links(xy, alt, on, on, np.random.default_rng(3))
    assert nbr.shape == (60, k)
    assert in_range.all()
    assert not (nbr == np.arange(60)[:, None]).any()
    assert (nbr >= 0).sum(1).max() <= k and (nbr >= 0).mean() > 0.8
    for i in range(60):
        heard = nbr[i][nbr[i] >= 0]
        assert len(set(heard)) == len(heard)
        d = np.hypot(*(xy[heard] - xy[i]).T)
        assert np.all(np.diff(d) >= 0)


def test_dead_and_silent_drones_send_nothing_and_dead_hear_nothing():
    c = make()
    xy, alt = swarm(40)
    alive = np.ones(40, dtype=bool)
    alive[:10] = False
    talking = np.ones(40, dtype=bool)
    talking[10:20] = False
    rng = np.random.default_rng(4)
    for _ in range(20):
        nbr, in_range = c.links(xy, alt, alive, talking, rng)
        assert np.all(nbr[:10] == -1) and not in_range[:10].any()
        assert not np.isin(nbr, np.arange(20)).any()
        assert not c.command_link(xy, alt, alive, rng)[:10].any()
    nbr, _ = c.links(xy, alt, alive, np.zeros(40, dtype=bool), rng)
    assert np.all(nbr == -1)


def test_drones_beyond_reach_are_never_heard():
    c = flat()
    xy = np.array([[500.0, 500.0], [500.0 + 1.01 * c.reach_m, 500.0]])
    on = np.ones(2, dtype=bool)
    rng = np.random.default_rng(6)
    assert all((c.links(xy, np.full(2, 80.0), on, on, rng)[0] == -1).all() for _ in range(50))
    # at 1.5x the median range shadowing still carries some packets
    xy[1, 0] = 500.0 + 1.5 * c.cfg.radio_range_m
    heard = sum(int((c.links(xy, np.full(2, 80.0), on, on, rng)[0] >= 0).sum()) for _ in range(200))
    assert 0 < heard < 200
