"""Coverage.scan marks every footprint at once; it must equal drones marking one after another."""

import numpy as np
import pytest

import twin
from twin.sensing import PAIRWISE_BLOCK, Coverage, segment_sums


def sequential_scan(cov: Coverage, t_s, xy, agl_m, scanning):
    """The definition: drones in index order, each seeing what the earlier ones left."""
    n = len(xy)
    new, red, refresh = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros(n)
    kg = cov.kgrid
    half = cov.half_width_m(agl_m)
    idx = np.nonzero(scanning)[0]
    win, kwin = cov.windows(xy[idx], half[idx])
    for i, (c0, c1, r0, r1), (kc0, kc1, kr0, kr1) in zip(idx, win, kwin, strict=True):
        if c1 > c0 and r1 > r0:
            ls, inside = cov.last_seen[r0:r1, c0:c1], cov.corridor[r0:r1, c0:c1]
            new[i] = np.count_nonzero(inside & (ls < t_s - cov.tau_s))
            red[i] = np.count_nonzero(inside & (ls >= t_s - cov.redundant_s)
                                      & ((ls < t_s - cov.dt_s - 1e-9) | (ls >= t_s)))
            refresh[i] = float(np.minimum((t_s - ls[inside]) / cov.tau_s, 1.0).sum())
            ls[inside] = t_s
        know = cov.knowledge[i].reshape(kg.n_rows, kg.n_cols)
        if kc1 > kc0 and kr1 > kr0:
            know[kr0:kr1, kc0:kc1] = t_s
        else:
            know[kg.index(xy[i])] = t_s
    return new, red, refresh


@pytest.mark.parametrize("spread_m", [60.0, 400.0])
def test_scan_equals_drones_marking_one_after_another(spread_m):
    env = twin.make_env("normal", n_drones=40)
    fast, ref = Coverage(env.scenario, env.map), Coverage(env.scenario, env.map)
    fast.reset(40)
    ref.reset(40)
    rng = np.random.default_rng(0)
    x0, y0, x1, y1 = env.map.bounds
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    overlaps = 0
    for t in range(1, 80):
        xy = centre + rng.normal(0, spread_m, (40, 2))
        xy[:3] = [x0 - 50.0, y0 - 50.0]  # off the map: clipped windows
        agl, scanning = rng.uniform(0, 150, 40), rng.random(40) < 0.7
        got, want = fast.scan(float(t), xy, agl, scanning), sequential_scan(ref, float(t), xy, agl, scanning)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)  # bit for bit, refresh included
        np.testing.assert_array_equal(fast.last_seen, ref.last_seen)
        np.testing.assert_array_equal(fast.knowledge, ref.knowledge)
        overlaps += int(want[1].sum())
    assert overlaps > 50  # footprints overlapped within steps: the order mattered


@pytest.mark.parametrize("longest", [7, 20, PAIRWISE_BLOCK - 1, 300])
def test_segment_sums_are_numpys_sums_bit_for_bit(longest):
    """Segments of every length up to ``longest`` (past numpy's pairwise block: the per-segment path),
    empty ones and zeros included, at several scales."""
    rng = np.random.default_rng(longest)
    for _ in range(200):
        counts = rng.integers(0, longest + 1, int(rng.integers(1, 40)))
        counts[rng.random(len(counts)) < 0.1] = 0
        values = rng.random(counts.sum()) * 10.0 ** rng.integers(-300, 300)
        values[rng.random(len(values)) < 0.2] = 0.0
        ends = np.cumsum(counts)
        want = np.array([np.add.reduce(values[e - n:e]) for e, n in zip(ends, counts, strict=True)])
        got = segment_sums(values, np.repeat(np.arange(len(counts)), counts), len(counts))
        assert got.tobytes() == want.tobytes()
