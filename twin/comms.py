"""Drone radio and command link from a link budget: path loss, terrain, jamming, packet errors.

A drone that broadcasts this step sends its position, altitude, battery, coverage
knowledge and known alerts. Whether a packet arrives follows a link budget, in dB:

    P_rx = EIRP - PL(d) - X - J,   SINR = P_rx / (N + sum_j I_j)  (linear units)

* Path loss, log-distance (Rappaport, *Wireless Communications*, 2nd ed., sec. 4.9):
  PL(d) = FSPL(d0) + 10 n log10(d / d0), d0 = 1 m, FSPL(d0) = 20 log10(4 pi d0 / lambda)
  (40.05 dB at 2.4 GHz; closer than d0 counts as d0); d is the 3-D distance between the
  antennas: a drone's at its position and MSL altitude, a base station's
  ``base_antenna_m`` above the ground. n = ``path_loss_exponent``, 2.01 by default: the
  open-field exponent of Yanmaz, Kuschnig, Bettstetter ("Achieving air-ground
  communications in 802.11 networks with three-dimensional aerial mobility", IEEE INFOCOM
  2013: a quadrotor to ground, 802.11 at 5 GHz), as tabulated among the measurement
  campaigns of Khawaja et al. ("A survey of air-to-ground propagation channel modeling for
  unmanned aerial vehicles", IEEE Commun. Surveys Tuts. 21(3), 2019); near free space, as
  a clear air-to-air path is.
* Shadowing X ~ N(0, ``shadowing_std_db``), drawn per link per step; the 3 dB default lies
  inside the 2.79-5.3 dB of Khawaja et al.'s own suburban/open-field measurements in the
  same survey's table.
* Terrain: J is the ITU-R P.526 (sec. 4.1) single knife-edge loss,
  J(nu) = 6.9 + 20 log10(sqrt((nu - 0.1)^2 + 1) + nu - 0.1) dB for nu > -0.78, else 0
  (6.0 dB at grazing, nu = 0), with nu = h sqrt(2 (d1 + d2) / (lambda d1 d2)) at the point
  of the path where nu is largest: h is the ground (or ridge top) above the straight
  antenna-to-antenna line, d1 and d2 the distances to its ends. The ground is
  ``BorderMap.elevation_at`` sampled at ``LOS_SAMPLES`` evenly spaced points of the path
  (the midpoint among them; on the normal map 11 points stay within 1.1 dB of 95 points
  for 99 % of 6-km ground-to-air paths). A ridge (``height_m`` above the ground along its
  polyline) is a knife edge exactly where the path's ground track crosses one of its
  segments, each lengthened by ``radius_m`` at both ends for its rounded ends, so a ridge
  a few metres wide cannot slip between samples. Paths whose lower end clears the highest
  ground (or ridge top) by the nu = -0.78 margin are not sampled at all. Masts are thin and
  ignored. Low drones behind hills and ridges lose their links; climbing brings them back.
* Receiver: N = -174 dBm/Hz + 10 log10(``bandwidth_hz``) + ``noise_figure_db`` (-94.0 dBm
  by default), 0 dBi antennas (any gain is in the EIRPs). Each jamming zone of the map is
  a jammer ``JAMMER_ANTENNA_M`` above the ground at its centre radiating
  ``JammingZone.eirp_dbm``; it adds I = eirp - PL(d) - J at each receiver (mean path loss,
  its terrain loss included, no shadowing). A jammer of EIRP P stops a 300 m link between
  drones at 80 m (PER 0.5) out to about 300 m x 10^((P - 4 dBm) / 20.1) from itself.
* Packet errors: DBPSK, bit error rate 0.5 exp(-Eb/N0) (Proakis & Salehi, *Digital
  Communications*, 5th ed., ch. 4, binary DPSK), Eb/N0 = SINR (bit rate = bandwidth), PER = 1 - (1 -
  BER)^(8 ``packet_bytes``). A packet arrives with probability (1 - PER)(1 -
  ``base_drop_prob``) (the second term: collisions, not the channel). PER = 0.5 needs an
  SINR of 8.6 dB for the default 256-byte packet.

Transmit powers are calibrated, not chosen: the drone radio's EIRP puts the median range
(PER 0.5, no shadowing, clear line of sight, no jamming) at ``radio_range_m``, the base
station's at ``command_range_m``. With the defaults (800 m, 6 km, 2.4 GHz, n = 2.01,
20 MHz, NF 7 dB) that is 13.0 dBm (20 mW) for a drone and 30.6 dBm (1.2 W) for a base. The
drone's is low - below the 20 dBm EIRP ETSI EN 300 328 allows at 2.4 GHz - which is the
conservative assumption for a small mesh radio with a poorly placed antenna. Because the
exponent is near 2, ranges scale almost as 10^(dB / 20): 6 dB more power doubles them.

A drone hears at most ``max_messages_per_step`` of the nearest broadcasters (a k-d tree
over horizontal positions, radius ``reach_m``: beyond it even +3 sigma shadowing in clear
line of sight leaves under 1 % success), in distance order, each link succeeding with its
own probability. A peer is "in range" (the ``comms_loss`` event) when its mean SINR reaches
the PER-0.5 threshold, i.e. within the median range once terrain and jamming are counted.
``relay_hops`` > 1 repeats the merge over the same links, so a broadcaster relays what it
just heard. Orders reach a drone from the base with the best mean SINR among the bases
within reach (the same 1 % at +3 sigma rule), through the same budget with the base's
EIRP. ``links`` evaluates the base and jammer paths with the drone pairs in one budget call
and hands the receivers' terms on for the orders at the same positions. ``links_batch`` and
``commands`` do the same for the W worlds of a batch that share one radio model, every
world's paths in one call: each budget is elementwise in its path, so a world's answer is
the one it gets alone. Random draws are one fixed-shape block per world and call (N x K for
links, N for orders; shadowing, then the success draw), whatever the positions.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq
from scipy.spatial import cKDTree

from twin.config import CommsConfig
from twin.terrain import BorderMap

SPEED_OF_LIGHT_MPS = 299_792_458.0
THERMAL_NOISE_DBM_PER_HZ = -174.0  # kT at 290 K
REFERENCE_DISTANCE_M = 1.0  # d0 of the log-distance model
JAMMER_ANTENNA_M = 2.0  # a ground jammer's antenna above the ground
LOS_SAMPLES = 11  # ground samples per path, evenly spaced (odd: the midpoint is one)
KNIFE_EDGE_NU_MIN = -0.78  # ITU-R P.526: no diffraction loss below this
REACH_SIGMAS = 3.0  # the k-d tree radius: shadowing this many std above the mean ...
REACH_SUCCESS = 0.01  # ... still short of this success probability


def fspl_db(d_m, frequency_hz: float) -> np.ndarray:
    """Free-space path loss 20 log10(4 pi d / lambda) in dB (Friis)."""
    return 20.0 * np.log10(4.0 * np.pi * np.asarray(d_m, dtype=float) * frequency_hz / SPEED_OF_LIGHT_MPS)


def knife_edge_loss_db(nu) -> np.ndarray:
    """ITU-R P.526 single knife-edge diffraction loss J(nu) in dB: 0 for nu <= -0.78, 6.0 dB at nu = 0."""
    nu = np.asarray(nu, dtype=float)
    v = np.maximum(nu, KNIFE_EDGE_NU_MIN) - 0.1
    return np.where(nu > KNIFE_EDGE_NU_MIN, 6.9 + 20.0 * np.log10(np.sqrt(v * v + 1.0) + v), 0.0)


def dbpsk_packet_success(sinr_db, packet_bits: int) -> np.ndarray:
    """1 - PER for DBPSK: BER = 0.5 exp(-Eb/N0) (Proakis), Eb/N0 = SINR, PER = 1 - (1 - BER)^bits."""
    ber = 0.5 * np.exp(-(10.0 ** (np.asarray(sinr_db, dtype=float) / 10.0)))
    return np.exp(packet_bits * np.log1p(-ber))


def dbpsk_sinr_db_for(success: float, packet_bits: int) -> float:
    """The SINR (dB) at which a DBPSK packet of ``packet_bits`` arrives with probability ``success``."""
    ber = -np.expm1(np.log(success) / packet_bits)
    return float(10.0 * np.log10(np.log(0.5 / ber)))


class Comms:
    """The swarm's radio (drone to drone) and the base stations' command link, from one link budget."""

    def __init__(self, cfg: CommsConfig, border_map: BorderMap):
        self.cfg = cfg
        self.map = border_map
        self.base_xy = border_map.base_xy
        self.wavelength_m = SPEED_OF_LIGHT_MPS / cfg.frequency_hz
        self.noise_dbm = float(THERMAL_NOISE_DBM_PER_HZ + 10.0 * np.log10(cfg.bandwidth_hz) + cfg.noise_figure_db)
        self.packet_bits = 8 * cfg.packet_bytes
        self.median_sinr_db = dbpsk_sinr_db_for(0.5, self.packet_bits)
        self._pl0_db = float(fspl_db(REFERENCE_DISTANCE_M, cfg.frequency_hz))
        # calibrated transmitters: mean SINR at the median range is the PER-0.5 threshold
        self.drone_eirp_dbm = float(self.noise_dbm + self.median_sinr_db + self.path_loss_db(cfg.radio_range_m))
        self.base_eirp_dbm = float(self.noise_dbm + self.median_sinr_db + self.path_loss_db(cfg.command_range_m))
        # weakest mean power worth a budget: +3 sigma shadowing still leaves it under 1 % success
        reach_sinr_db = dbpsk_sinr_db_for(REACH_SUCCESS, self.packet_bits) - REACH_SIGMAS * cfg.shadowing_std_db
        self.min_rx_dbm = float(self.noise_dbm + reach_sinr_db)
        pl_reach_db = self.drone_eirp_dbm - self.min_rx_dbm - self._pl0_db
        self.reach_m = float(REFERENCE_DISTANCE_M * 10.0 ** (pl_reach_db / (10.0 * cfg.path_loss_exponent)))
        m = border_map
        self.base_xyz = self._on_ground(m.base_xy, cfg.base_antenna_m)
        self.jam_xyz = self._on_ground(m.jam_center, JAMMER_ANTENNA_M)
        self.jam_eirp_dbm = np.asarray(m.jam_eirp_dbm, dtype=float)
        self._ridge_segments(m)
        # bilinear ground never rises above the highest cell centre: the bound for paths that need no sampling
        self._terrain_top_m = float(m.elevation_m.max())
        self._ridge_top_m = self._terrain_top_m + self.ridge_height_m
        t = np.arange(1, LOS_SAMPLES + 1) / (LOS_SAMPLES + 1.0)
        self._t, self._w = t, 1.0 / np.sqrt(t * (1.0 - t))

    def _ridge_segments(self, m: BorderMap) -> None:
        """Each ridge polyline segment, lengthened by radius_m at both ends (its rounded ends), with the ground
        along it sampled every half cell (the ridge top follows the ground)."""
        segs = [(pts[i], pts[i + 1], r, h) for pts, r, h in m.ridges for i in range(len(pts) - 1)]
        a = np.array([s[0] for s in segs], dtype=float).reshape(-1, 2)
        b = np.array([s[1] for s in segs], dtype=float).reshape(-1, 2)
        self.ridge_radius_m = np.array([s[2] for s in segs], dtype=float)
        self.ridge_height_m = np.array([s[3] for s in segs], dtype=float)
        length = np.maximum(np.hypot(*(b - a).T), 1e-9)
        ext = (b - a) / length[:, None] * self.ridge_radius_m[:, None]
        self.ridge_a, self.ridge_b = a - ext, b + ext
        n_prof = np.ceil((length + 2 * self.ridge_radius_m) / (0.5 * m.grid.cell_m)).astype(np.int64) + 1
        self._prof_start = np.concatenate([[0], np.cumsum(n_prof)[:-1]]).astype(np.int64)
        self._prof_n = n_prof
        along = [np.linspace(0.0, 1.0, k) for k in n_prof]
        pts = [self.ridge_a[i] + f[:, None] * (self.ridge_b[i] - self.ridge_a[i]) for i, f in enumerate(along)]
        self._prof_m = m.elevation_at(np.concatenate(pts)) if segs else np.zeros(0)

    def _on_ground(self, xy: np.ndarray, height_m: float) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return np.column_stack([xy, self.map.elevation_at(xy) + height_m])

    def path_loss_db(self, d_m) -> np.ndarray:
        """Mean log-distance path loss (dB) over 3-D distance ``d_m`` (m): no shadowing, no terrain."""
        d = np.maximum(np.asarray(d_m, dtype=float), REFERENCE_DISTANCE_M)
        return self._pl0_db + 10.0 * self.cfg.path_loss_exponent * np.log10(d / REFERENCE_DISTANCE_M)

    def obstruction_loss_db(self, a_xyz: np.ndarray, b_xyz: np.ndarray) -> np.ndarray:
        """Knife-edge loss J (dB) of each path a -> b (M, 3) from the ground and ridges (see module doc)."""
        a, b = np.asarray(a_xyz, dtype=float).reshape(-1, 3), np.asarray(b_xyz, dtype=float).reshape(-1, 3)
        ab = b - a
        return self._loss_db(a, ab, np.maximum(np.sqrt((ab * ab).sum(-1)), REFERENCE_DISTANCE_M))

    def _loss_db(self, a: np.ndarray, ab: np.ndarray, d: np.ndarray) -> np.ndarray:
        """J (dB) of the paths from a (M, 3) along ab (M, 3), d (M,) their lengths (>= d0)."""
        scale = np.sqrt(2.0 / self.wavelength_m / d)  # nu = g scale, d1 = t d, d2 = (1 - t) d
        # g = max over the path of h / sqrt(t (1 - t)). A path whose lower end clears an obstacle's top by
        # 0.39 / scale has g <= -0.78 / scale: no loss, and it is not sampled.
        low = np.minimum(a[:, 2], a[:, 2] + ab[:, 2]) + 0.5 * KNIFE_EDGE_NU_MIN / scale
        g = np.full(len(a), -np.inf)
        near = np.flatnonzero(low < self._terrain_top_m)
        if near.size:
            an, abn = a[near], ab[near]
            pts = an[:, None, :2] + abn[:, None, :2] * self._t[:, None]
            h = self.map.elevation_at(pts) - an[:, 2:3] - abn[:, 2:3] * self._t
            g[near] = (h * self._w).max(1)
        if self.ridge_a.size:
            self._ridges_into(g, a, ab, low)
        return knife_edge_loss_db(g * scale)

    def _ridges_into(self, g: np.ndarray, a: np.ndarray, ab: np.ndarray, low: np.ndarray) -> None:
        """Raise g (see _loss_db) where a path's ground track crosses a ridge segment below its top."""
        s = self.ridge_b - self.ridge_a
        wx, wy = self.ridge_a[:, 0] - a[:, 0:1], self.ridge_a[:, 1] - a[:, 1:2]  # (M, R)
        rx, ry = ab[:, 0:1], ab[:, 1:2]
        den = rx * s[:, 1] - ry * s[:, 0]
        tn, fn, den2 = (wx * s[:, 1] - wy * s[:, 0]) * den, (wx * ry - wy * rx) * den, den * den
        # crossing: 0 <= tn / den <= 1 and 0 <= fn / den <= 1 (den = 0: parallel, none)
        cross = (tn >= 0.0) & (tn <= den2) & (fn >= 0.0) & (fn <= den2) & (den2 > 0.0)
        li, ri = np.nonzero(cross & (low[:, None] < self._ridge_top_m))
        if li.size == 0:
            return
        den2 = den2[li, ri]
        t = np.minimum(np.maximum(tn[li, ri] / den2, 1e-6), 1.0 - 1e-6)
        f = fn[li, ri] / den2
        x = f * (self._prof_n[ri] - 1)
        k = np.minimum(x.astype(np.int64), self._prof_n[ri] - 2)
        frac, k = x - k, k + self._prof_start[ri]
        top = self._prof_m[k] * (1.0 - frac) + self._prof_m[k + 1] * frac + self.ridge_height_m[ri]
        np.maximum.at(g, li, (top - a[li, 2] - t * ab[li, 2]) / np.sqrt(t * (1.0 - t)))

    def _rx_dbm(self, eirp_dbm, a_xyz: np.ndarray, b_xyz: np.ndarray) -> np.ndarray:
        """Mean received power (dBm) at b from a (M, 3): EIRP - PL(d) - J, no shadowing."""
        ab = b_xyz - a_xyz
        d = np.maximum(np.sqrt((ab * ab).sum(-1)), REFERENCE_DISTANCE_M)
        return eirp_dbm - self.path_loss_db(d) - self._loss_db(a_xyz, ab, d)

    def _jammer_paths(self, rx_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(EIRP, source, receiver) of every jammer -> receiver path, jammer-major."""
        n_j, n_r = len(self.jam_xyz), len(rx_xyz)
        return np.repeat(self.jam_eirp_dbm, n_r), np.repeat(self.jam_xyz, n_r, axis=0), np.tile(rx_xyz, (n_j, 1))

    def _floor_dbm(self, jammer_rx_dbm: np.ndarray, n_r: int) -> np.ndarray:
        """N + the sum of the jammers' mean powers (jammer-major, as _jammer_paths) at n_r receivers."""
        i_mw = (10.0 ** (jammer_rx_dbm.reshape(-1, n_r) / 10.0)).sum(0)
        return 10.0 * np.log10(10.0 ** (self.noise_dbm / 10.0) + i_mw)

    def noise_and_interference_dbm(self, rx_xyz: np.ndarray) -> np.ndarray:
        """N + the sum of the jammers' mean interference (dBm) at each receiver (M, 3)."""
        rx_xyz = np.asarray(rx_xyz, dtype=float).reshape(-1, 3)
        if len(self.jam_xyz) == 0:
            return np.full(len(rx_xyz), self.noise_dbm)
        return self._floor_dbm(self._rx_dbm(*self._jammer_paths(rx_xyz)), len(rx_xyz))

    def _receiver_terms(self, drone: np.ndarray, a: np.ndarray, b: np.ndarray):
        """For the receivers (A, 3): (noise + interference floor (A,), the best base's mean power at each
        (A,), -inf beyond every base's reach), both dBm, and the mean power of the drone paths a -> b (P, 3).
        All paths go through one budget call."""
        n_a = len(drone)
        free = self.base_eirp_dbm - self.path_loss_db(np.sqrt(((drone[:, None] - self.base_xyz[None]) ** 2).sum(-1)))
        di, bj = np.nonzero(free >= self.min_rx_dbm)  # the bases within reach
        jam_eirp, jam_src, jam_dst = self._jammer_paths(drone)
        eirp = [np.full(len(di), self.base_eirp_dbm), jam_eirp, np.full(len(a), self.drone_eirp_dbm)]
        rx = self._rx_dbm(np.concatenate(eirp), np.concatenate([self.base_xyz[bj], jam_src, a]),
                          np.concatenate([drone[di], jam_dst, b]))
        k1, k2 = len(di), len(di) + len(jam_eirp)
        base = np.full(n_a, -np.inf)
        np.maximum.at(base, di, rx[:k1])
        floor = self._floor_dbm(rx[k1:k2], n_a) if len(self.jam_xyz) else np.full(n_a, self.noise_dbm)
        return floor, base, rx[k2:]

    def receiver_terms(self, xyz: np.ndarray, alive: np.ndarray, a: np.ndarray | None = None,
                       b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(floor, best base's mean power) in dBm at each drone (M, 3), -inf where not alive, and the mean
        power of the drone paths a -> b (P, 3) (none by default): :meth:`_receiver_terms` on the live rows."""
        no_paths = np.zeros((0, 3))
        floor, base, pair_dbm = np.full(len(xyz), -np.inf), np.full(len(xyz), -np.inf), np.zeros(0)
        idx = np.nonzero(alive)[0]
        if len(idx):
            floor[idx], base[idx], pair_dbm = self._receiver_terms(xyz[idx], no_paths if a is None else a,
                                                                   no_paths if b is None else b)
        return floor, base, pair_dbm

    def _success(self, sinr_db: np.ndarray) -> np.ndarray:
        return dbpsk_packet_success(sinr_db, self.packet_bits) * (1.0 - self.cfg.base_drop_prob)

    def success_prob(self, a_xyz: np.ndarray, b_xyz: np.ndarray) -> np.ndarray:
        """Mean probability (no shadowing) that a drone at a (M, 3) reaches one at b (M, 3): terrain and the
        jammers at b counted, base_drop_prob included."""
        a, b = np.asarray(a_xyz, dtype=float).reshape(-1, 3), np.asarray(b_xyz, dtype=float).reshape(-1, 3)
        return self._success(self._rx_dbm(self.drone_eirp_dbm, a, b) - self.noise_and_interference_dbm(b))

    def median_range_m(self, agl_m: float) -> float:
        """Median drone-to-drone range (m) at equal height ``agl_m`` over flat open ground, no jamming.

        Clear of the ground it is radio_range_m. Very low, the ground enters the first Fresnel zone: over flat
        ground the midpoint has the largest nu = -agl sqrt(8 / (lambda d)), and d solves
        EIRP - PL(d) - J(nu) = N + SINR_50."""

        def margin(d):
            nu = -agl_m * np.sqrt(8.0 / (self.wavelength_m * d))
            budget = self.drone_eirp_dbm - self.path_loss_db(d) - knife_edge_loss_db(nu)
            return float(budget - self.noise_dbm - self.median_sinr_db)

        hi = self.cfg.radio_range_m
        if margin(hi) >= 0.0:
            return hi
        if margin(REFERENCE_DISTANCE_M) <= 0.0:
            return REFERENCE_DISTANCE_M
        return float(brentq(margin, REFERENCE_DISTANCE_M, hi, xtol=1e-6 * hi))

    def _candidates(self, xy: np.ndarray, senders: np.ndarray, receivers: np.ndarray) -> np.ndarray:
        """(len(receivers), K) nearest senders within reach_m, in distance order, not the receiver; -1 pads."""
        k = self.cfg.max_messages_per_step
        tree = cKDTree(xy[senders])
        kq = min(k + 1, len(senders))
        d, j = tree.query(xy[receivers], k=kq, distance_upper_bound=self.reach_m)
        d, j = d.reshape(len(receivers), kq), j.reshape(len(receivers), kq)
        cand = np.where(np.isfinite(d), senders[np.minimum(j, len(senders) - 1)], -1)
        cand[cand == receivers[:, None]] = -1  # a drone does not hear itself
        order = np.argsort(cand < 0, axis=1, kind="stable")
        cand = np.take_along_axis(cand, order, axis=1)[:, :k]
        if cand.shape[1] < k:
            cand = np.pad(cand, ((0, 0), (0, k - cand.shape[1])), constant_values=-1)
        return cand

    def links(self, xy, alt_msl_m, alive, broadcasting, rng: np.random.Generator):
        """Return (nbr, in_range): nbr (N, K) sender indices heard this step (-1 = none), in distance order;
        in_range (N,) bool, true where some candidate sender's mean SINR reaches the PER-0.5 threshold."""
        nbr, in_range, _ = self.links_batch(xy, alt_msl_m, alive, broadcasting, [rng])
        return nbr, in_range

    def links_batch(self, xy, alt_msl_m, alive, broadcasting, rngs: list[np.random.Generator]):
        """:meth:`links` for W worlds of N drones on this radio model at once, rows world-major (W N, ...),
        ``rngs`` one per world: (nbr (W N, K), each world's own drone indices; in_range (W N,); the
        receiver terms (floor, base) of :meth:`receiver_terms` for :meth:`commands`). Each world draws its
        own block, and every budget is elementwise in its path, so world w's answer is what ``links`` gives
        it alone; the budgets of all worlds go through one call."""
        k, n = self.cfg.max_messages_per_step, len(xy) // len(rngs)
        draws = [(r.standard_normal((n, k)), r.random((n, k))) for r in rngs]
        shadow_db = np.concatenate([s for s, _ in draws]) * self.cfg.shadowing_std_db
        draw = np.concatenate([d for _, d in draws])
        cand = np.full((len(xy), k), -1, dtype=np.int64)
        for w in range(len(rngs)):
            r = slice(w * n, (w + 1) * n)
            senders, receivers = np.nonzero(alive[r] & broadcasting[r])[0], np.nonzero(alive[r])[0]
            if len(senders) and len(receivers):
                got = self._candidates(xy[r], senders, receivers)
                cand[w * n + receivers] = np.where(got >= 0, got + w * n, -1)
        xyz = np.column_stack([xy, alt_msl_m])
        floor_dbm, base_dbm, sinr_db, rx, slot, tx = self._pair_sinr(xyz, alive, cand)
        in_range = np.zeros(len(xy), dtype=bool)
        in_range[rx[sinr_db >= self.median_sinr_db]] = True
        ok = draw[rx, slot] < self._success(sinr_db - shadow_db[rx, slot])
        nbr = np.full((len(xy), k), -1, dtype=np.int64)
        nbr[rx[ok], slot[ok]] = tx[ok] - (rx[ok] // n) * n
        return nbr, in_range, (floor_dbm, base_dbm)

    def _pair_sinr(self, xyz: np.ndarray, alive: np.ndarray, cand: np.ndarray):
        """The receiver terms at the live rows of ``xyz`` (M, 3) and the mean SINR (dB) of every candidate
        link (rx, slot) <- tx of ``cand`` (M, K): (floor, base, sinr, rx, slot, tx)."""
        m = len(xyz)
        rx, slot = np.nonzero(cand >= 0)
        tx = cand[rx, slot]
        # the path terms are symmetric: one budget per unordered pair
        pair, inv = np.unique(np.minimum(rx, tx) * m + np.maximum(rx, tx), return_inverse=True)
        floor_dbm, base_dbm, pair_dbm = self.receiver_terms(xyz, alive, xyz[pair // m], xyz[pair % m])
        return floor_dbm, base_dbm, pair_dbm[inv] - floor_dbm[rx], rx, slot, tx

    def command_link(self, xy, alt_msl_m, alive, rng: np.random.Generator) -> np.ndarray:
        """Whether orders reach each drone this step, from the base with the best mean SINR (terrain counted)."""
        return self.commands(alive, [rng], self.receiver_terms(np.column_stack([xy, alt_msl_m]), alive)[:2])

    def commands(self, alive, rngs: list[np.random.Generator], terms: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """:meth:`command_link` for W worlds (rows world-major, ``rngs`` one per world) from their receiver
        terms (floor, base) at the current positions (:meth:`receiver_terms`, or :meth:`links_batch`'s)."""
        n = len(alive) // len(rngs)
        draws = [(r.standard_normal(n), r.random(n)) for r in rngs]
        shadow_db = np.concatenate([s for s, _ in draws]) * self.cfg.shadowing_std_db
        draw = np.concatenate([d for _, d in draws])
        ok = np.zeros(len(alive), dtype=bool)
        idx = np.nonzero(alive)[0]
        if len(idx) == 0 or len(self.base_xyz) == 0:
            return ok
        floor_dbm, base_dbm = terms
        sinr_db = base_dbm[idx] - floor_dbm[idx]
        ok[idx] = draw[idx] < self._success(sinr_db - shadow_db[idx])
        return ok

    def merge(self, values: np.ndarray, nbr: np.ndarray, op=np.maximum) -> np.ndarray:
        """One value row per drone merged with what its links carried, ``relay_hops`` times
        (each hop merges what the senders held before it). ``op`` is an exact, order-free
        reduction (maximum, logical or): an empty link slot reads the receiver's own row, which
        changes nothing, so every slot is one gather of all rows and one reduction over the slots."""
        out = values
        if not (nbr >= 0).any():
            return out
        src = np.where(nbr >= 0, nbr, np.arange(len(nbr))[:, None]).T  # (K, N)
        for _ in range(self.cfg.relay_hops):
            out = op(out, op.reduce(out[src], axis=0))
        return out
