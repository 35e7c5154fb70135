"""Markov chain: fit, sampling, file format, default chain (synthtraj.generator.chain)."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from synthtraj.errors import ChainError
from synthtraj.generator.chain import (
    DEFAULT_CHAIN_PATH,
    FORMAT_VERSION,
    ChainConfig,
    MarkovChain,
    default_chain,
    glitch_offsets,
    track_offsets,
)
from synthtraj.geometry import from_offsets, to_offsets

PAPER = {"smooth": 1, "still": 0.0, "regime": 0, "sqrt_rho": False}  # raw offsets clustered as the paper does


def _track(rho: np.ndarray, theta_deg: np.ndarray, start=(0.0, 0.0), h0: float = 0.0) -> np.ndarray:
    """Track from a first step of length rho[0] along h0, then offsets (rho[1:], theta)."""
    off = np.stack([rho[1:], theta_deg], axis=1)
    first = np.asarray(start) + rho[0] * np.array([np.cos(h0), np.sin(h0)])
    return np.vstack([start, from_offsets(off, first, h0)])


def _random_tracks(n: int = 30, seed: int = 0) -> list[np.ndarray]:
    """Vehicle-like tracks: smooth speeds 0..2 m/step, small heading changes."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        t = rng.integers(40, 120)
        rho = np.clip(np.cumsum(rng.normal(0, 0.05, t)) + rng.uniform(0.2, 1.8), 0.01, 3)
        theta = rng.normal(0, 2.0, t - 1)
        out.append(_track(rho, theta, rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi)))
    return out


@pytest.fixture(scope="module")
def chain() -> MarkovChain:
    return MarkovChain.fit(_random_tracks(), ChainConfig(clusters=12, order=2, seed=0))


def test_alternating_offsets_give_alternating_chain():
    # Offsets alternate between 1 m straight and 2 m with +10 degrees: two clusters, 1 -> 2 -> 1 ... only.
    n = 40
    rho = np.where(np.arange(n) % 2 == 0, 1.0, 2.0)
    theta = np.where(np.arange(1, n) % 2 == 0, 0.0, 10.0)
    ch = MarkovChain.fit([_track(rho, theta)], ChainConfig(clusters=2, order=1, **PAPER))
    np.testing.assert_allclose(ch.centroids, [[1.0, 0.0], [2.0, 10.0]], atol=1e-9)
    counts = ch.tables[0].counts
    assert counts[0, 0] == 0 and counts[1, 1] == 0 and counts[0, 1] > 0 and counts[1, 0] > 0
    xy = ch.sample(5, 30, np.random.default_rng(1))
    off = to_offsets(xy)
    np.testing.assert_allclose(np.abs(np.diff(off[:, :, 0], axis=1)), 1.0, atol=1e-5)  # strictly alternating


def _persistence(xy: np.ndarray) -> float:
    """Correlation of one second's heading change with the next's, from step headings every 10 steps."""
    d = np.diff(xy, axis=1)
    h = np.arctan2(d[..., 1], d[..., 0])[:, ::10]
    dh = np.angle(np.exp(1j * np.diff(h, axis=1)))
    return float(np.corrcoef(dh[:, :-1].ravel(), dh[:, 1:].ravel())[0, 1])


def _w1(a: np.ndarray, b: np.ndarray, n: int = 1000) -> float:
    q = (np.arange(n) + 0.5) / n
    return float(np.mean(np.abs(np.quantile(a, q) - np.quantile(b, q))))


def _parked_and_moving(n: int = 24, seed: int = 0) -> list[np.ndarray]:
    """Every third track a parked vehicle (3 cm tracker jitter in any direction), the others cruising at
    0.3..1.6 m/step with small heading changes."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = int(rng.integers(80, 160))
        if i % 3 == 0:
            out.append(rng.uniform(-50, 50, 2) + rng.normal(0, 0.03, (t, 2)))
        else:
            rho = np.clip(rng.uniform(0.3, 1.6) + np.cumsum(rng.normal(0, 0.01, t)), 0.2, 2)
            out.append(_track(rho, rng.normal(0, 0.3, t - 1), rng.uniform(-50, 50, 2),
                              rng.uniform(-np.pi, np.pi)))
    return out


def test_track_offsets_raw_is_to_offsets_and_still_steps_hold_heading():
    xy = _random_tracks(1)[0]
    off, still = track_offsets(xy, smooth=1, still=0.0)
    np.testing.assert_allclose(off, to_offsets(xy), atol=1e-9)
    assert not still.any()
    # 20 m along +x at 1 m/step, a 3 s stop with 3 cm tracker jitter, then on along +x
    jitter = np.random.default_rng(0).normal(0, 0.03, (30, 2)) + [20.0, 0.0]
    xy = np.concatenate([np.c_[np.arange(21.0), np.zeros(21)], jitter,
                         np.c_[np.arange(21.0, 41), np.zeros(20)]])
    off, still = track_offsets(xy)
    assert 20 <= still.sum() <= 32 and np.all(off[still, 1] == 0) and np.all(off[still, 0] < 0.1)
    assert abs(off[:, 1].sum()) < 1e-6 and np.abs(off[:, 1]).sum() < 20  # no spin, on along +x
    raw = to_offsets(xy)
    assert np.mean(np.abs(raw[still, 1]) > 10) > 0.5 and np.abs(raw[:, 1]).sum() > 1000  # raw jitter spins


def test_still_steps_carry_no_heading_change():
    tracks = _parked_and_moving()
    ch = MarkovChain.fit(tracks, ChainConfig(clusters=8))
    slow = ch.members[:, 0] < ch.config.still
    assert slow.sum() > 100 and np.all(ch.members[slow, 1] == 0)
    xy = ch.sample(300, 59, np.random.default_rng(0))
    off = to_offsets(xy).reshape(-1, 2)
    assert (off[:, 0] < 0.05).sum() > 1000 and np.abs(off[off[:, 0] < 0.05, 1]).max() < 1e-6
    raw = MarkovChain.fit(tracks, ChainConfig(clusters=8, **PAPER))  # the paper's offsets: still steps spin
    off = to_offsets(raw.sample(300, 59, np.random.default_rng(0))).reshape(-1, 2)
    assert np.mean(np.abs(off[off[:, 0] < 0.05, 1]) > 10) > 0.5


def test_sampled_turns_persist():
    # Vehicles at ~1 m/step holding a turn of -3, 0 or +3 degrees per step for 3 s at a time, 2 cm noise.
    rng = np.random.default_rng(0)
    tracks = []
    for _ in range(24):
        omega = np.repeat(rng.choice([-3.0, 0.0, 3.0], 4), 30)
        xy = _track(np.full(len(omega), rng.uniform(0.8, 1.2)), omega[1:])
        tracks.append(xy + rng.normal(0, 0.02, xy.shape))
    real = np.stack([x[s : s + 60] for x in tracks for s in range(0, len(x) - 60, 10)])
    assert _persistence(real) > 0.6
    for order, bound in ((2, 0.6), (1, 0.5)):
        ch = MarkovChain.fit(tracks, ChainConfig(clusters=12, order=order))
        assert _persistence(ch.sample(400, 59, np.random.default_rng(0))) > bound
    raw = MarkovChain.fit(tracks, ChainConfig(clusters=12, **PAPER))  # raw heading noise: a random walk
    assert _persistence(raw.sample(400, 59, np.random.default_rng(0))) < 0.4


def test_sampled_speeds_follow_the_fitting_data():
    tracks = _parked_and_moving()
    real = np.stack([x[s : s + 60] for x in tracks for s in range(len(x) - 60)])  # the real 6 s windows
    ch = MarkovChain.fit(tracks, ChainConfig(clusters=12))
    assert ch.summary()["window_starts"] == len(real)
    syn = ch.sample(len(real), 59, np.random.default_rng(0))
    speed = [np.linalg.norm(np.diff(x, axis=1), axis=-1) for x in (real, syn)]  # m/step
    assert _w1(speed[0].ravel(), speed[1].ravel()) < 0.05
    slow = [np.mean(v[:, :19].mean(axis=1) < 0.1) for v in speed]  # pasts slower than 1 m/s
    assert 0.2 < slow[0] < 0.5 and abs(slow[0] - slow[1]) < 0.05


def test_summary_and_transition_rows(chain):
    s = chain.summary()
    assert s["clusters"] == 12 and s["order"] == 2 and s["tracks"] == 30 and s["tracks_used"] == 30
    assert s["offsets"] == sum(len(t) - 2 for t in _random_tracks()) and s["window_starts"] > 0
    assert s["states"] == len(chain.tables[-1].states) and s["nonzero_transitions"] > s["states"]
    for table in chain.tables:
        assert np.all(table.counts.sum(1) > 0)
        np.testing.assert_allclose(table.cdf[:, -1], 1.0)
    assert chain.members.dtype == np.float32 and len(chain.members) == s["offsets"]
    assert chain.initial.shape == (s["states"],) and chain.initial.sum() == s["window_starts"]
    assert np.all(np.diff(chain.member_start) > 0)


def test_sample_shape_start_and_determinism(chain):
    a = chain.sample(50, 40, np.random.default_rng(7))
    b = chain.sample(50, 40, np.random.default_rng(7))
    c = chain.sample(50, 40, np.random.default_rng(8))
    assert a.shape == (50, 41, 2) and a.dtype == np.float64
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(a[:, 0], 0.0)
    xy0 = np.array([3.0, -4.0])
    d = chain.sample(10, 5, np.random.default_rng(0), start_xy=xy0, start_heading=0.0)
    np.testing.assert_array_equal(d[:, 0], np.broadcast_to(xy0, (10, 2)))


def test_sampled_offsets_are_real_members(chain):
    h0 = 0.3
    xy = chain.sample(20, 30, np.random.default_rng(2), start_heading=h0)
    before = xy[:, :1] - np.array([np.cos(h0), np.sin(h0)])  # a virtual step along the start heading
    off = to_offsets(np.concatenate([before, xy], axis=1)).reshape(-1, 2)
    members = chain.members.astype(np.float64)
    d = np.abs(off[:, None, :] - members[None, :, :]).max(-1).min(-1)
    assert d.max() < 1e-3


def test_start_heading_sets_direction():
    straight = [_track(np.ones(50), np.zeros(49))]
    ch = MarkovChain.fit(straight, ChainConfig(clusters=1, order=1))
    xy = ch.sample(3, 10, np.random.default_rng(0), start_xy=[1.0, 1.0], start_heading=np.pi)
    np.testing.assert_allclose(xy[:, -1], np.broadcast_to([-9.0, 1.0], (3, 2)), atol=1e-5)
    np.testing.assert_allclose(ch.sample(1, 4, np.random.default_rng(0))[0, -1], [0, 4], atol=1e-5)  # +y


def test_start_rho_keeps_speed(chain):
    rng = np.random.default_rng(5)
    for target in (0.3, 1.0, 1.7):
        xy = chain.sample(400, 3, rng, start_rho=np.full(400, target))
        first = np.linalg.norm(xy[:, 1] - xy[:, 0], axis=-1)
        assert abs(np.median(first) - target) < 0.25
    free = np.linalg.norm(np.diff(chain.sample(400, 1, rng), axis=1), axis=-1)
    assert np.std(free) > 0.3  # without start_rho the first speed is spread out
    with pytest.raises(ChainError, match="start_rho"):
        chain.sample(2, 3, rng, start_rho=np.array([1.0, np.nan]))


@pytest.mark.parametrize("order", [1, 2, 3])
def test_orders_sample_long_without_stalling(order):
    ch = MarkovChain.fit(_random_tracks(10, seed=order), ChainConfig(clusters=8, order=order))
    assert len(ch.tables) == order and ch.tables[-1].states.shape[1] == order
    xy = ch.sample(100, 300, np.random.default_rng(0))
    assert np.isfinite(xy).all() and xy.shape == (100, 301, 2)


def test_back_off_for_state_never_left():
    # Cluster of 3 m steps appears only as the last offset: its state is never left, sampling must go on.
    rho = np.r_[np.ones(30), 3.0]
    # 1 -> 3 m: no glitch cut
    ch = MarkovChain.fit([_track(rho, np.zeros(30))], ChainConfig(clusters=2, order=2, max_jump=0))
    assert ch.summary()["dead_end_states"] == 1
    off = to_offsets(ch.sample(200, 100, np.random.default_rng(0)))
    assert np.isfinite(off).all()
    assert (off[..., 0] > 2.5).any()  # the rare cluster was reached, and the walk went on after it


def test_bad_tracks_and_options():
    good = _random_tracks(3)
    with pytest.raises(ChainError, match="track 1 holds NaN"):
        MarkovChain.fit([good[0], np.array([[0.0, 0.0], [np.nan, 1.0], [2.0, 2.0]])])
    with pytest.raises(ChainError, match="track 0: expected shape"):
        MarkovChain.fit([np.zeros((5, 3))])
    with pytest.raises(ChainError, match="no offsets"):
        MarkovChain.fit([np.zeros((1, 2)), np.zeros((2, 2))])
    with pytest.raises(ChainError, match="--clusters 1000 is larger"):
        MarkovChain.fit(good, ChainConfig(clusters=1000))
    with pytest.raises(ChainError, match=r"--clusters must be in \[1, 1000\], got 10000"):
        MarkovChain.fit(good, ChainConfig(clusters=10000))
    with pytest.raises(ChainError, match=r"--clusters must be in \[1, 1000\]"):
        MarkovChain.fit(good, ChainConfig(clusters=0))
    with pytest.raises(ChainError, match=r"--order must be in \[1, 3\]"):
        MarkovChain.fit(good, ChainConfig(order=4))
    for bad, match in (({"smooth": 4}, "smooth"), ({"regime": 20}, "regime"), ({"still": -1.0}, "still")):
        with pytest.raises(ChainError, match=match):
            MarkovChain.fit(good, ChainConfig(**bad))


def test_single_point_tracks_are_skipped():
    tracks = [*_random_tracks(3), np.zeros((1, 2))]
    ch = MarkovChain.fit(tracks, ChainConfig(clusters=4))
    assert ch.summary()["tracks"] == 4 and ch.summary()["tracks_used"] == 3


def _teleporting_tracks(n: int = 30) -> list[np.ndarray]:
    """`_random_tracks` with a tracker glitch in each: one step 3 m longer than its neighbours."""
    out = []
    for xy in _random_tracks(n):
        xy = xy.copy()
        d = xy[21] - xy[20]
        xy[21:] += 3.0 * d / np.linalg.norm(d)  # step 20 -> 21 jumps 3 m ahead, the rest moves with it
        out.append(xy)
    return out


def test_glitch_offsets_flag_the_jump_only():
    xy = _teleporting_tracks(1)[0]
    g = glitch_offsets(xy, 1.0)
    # offset k is step k + 1 (20 -> 21)
    assert g.shape == (len(xy) - 2,) and np.flatnonzero(g).tolist() == [19]
    assert not glitch_offsets(xy, 0.0).any()
    ramp = _track(np.linspace(0.0, 2.0, 60), np.zeros(59))  # 0 -> 20 m/s over 6 s: hard, but a car's
    assert not glitch_offsets(ramp, 1.0).any()


def test_glitches_are_clustered_but_never_drawn():
    """The glitch steps of real tracks shape the clusters as before but are no member, no count: a walk never
    jumps, where a chain fitted with --max-jump 0 (0.7.0's) draws the jumps as moves."""
    tracks = _teleporting_tracks()
    cut = MarkovChain.fit(tracks, ChainConfig(clusters=12, order=2))
    kept = MarkovChain.fit(tracks, ChainConfig(clusters=12, order=2, max_jump=0))
    assert cut.meta["glitch_steps"] == 30 and kept.meta["glitch_steps"] == 0
    np.testing.assert_allclose(cut.centroids, kept.centroids)  # the same K-means on the same steps
    jump = cut.centroids[:, 0] > 3.0  # the glitches' own cluster: kept (a file's clusters all have members),
    assert jump.any() and cut.unigram[jump].sum() == 0 < kept.unigram[jump].sum()  # but never reached
    for ch, jumps in ((cut, False), (kept, True)):
        rho = to_offsets(ch.sample(400, 200, np.random.default_rng(0)))[..., 0]
        assert bool((np.abs(np.diff(rho, axis=1)) > 2.0).any()) is jumps


def test_chain_files_before_the_glitch_cut_load_as_they_were(chain, tmp_path):
    """A file written before max_jump existed (no such config key) loads as fitted without the cut, its
    recorded sha256 still valid."""
    old = MarkovChain.fit(_random_tracks(), ChainConfig(clusters=12, order=2, max_jump=0))
    old.save(tmp_path / "old.npz")
    with np.load(tmp_path / "old.npz") as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["config"]["max_jump"]
    np.savez(tmp_path / "old.npz", **{**arrays, "meta": np.array(json.dumps(meta))})
    loaded = MarkovChain.load(tmp_path / "old.npz")
    assert loaded.config.max_jump == 0 and loaded.sha256 == old.sha256 == meta["sha256"]
    assert chain.config.max_jump == 1.0 and chain.sha256 != old.sha256  # the cut is part of the digest


def test_save_load_round_trip(chain, tmp_path):
    path = tmp_path / "c.npz"
    chain.save(path)
    loaded = MarkovChain.load(path)
    assert loaded.sha256 == chain.sha256 and loaded.config == chain.config
    np.testing.assert_array_equal(loaded.centroids, chain.centroids)
    for a, b in zip(loaded.tables, chain.tables, strict=True):
        np.testing.assert_array_equal(a.counts, b.counts)
    np.testing.assert_array_equal(
        loaded.sample(10, 20, np.random.default_rng(0)), chain.sample(10, 20, np.random.default_rng(0))
    )
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]  # no temp file left
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
    assert meta["config"]["clusters"] == 12 and meta["package_version"] and meta["sha256"] == chain.sha256


def test_sha256_depends_on_content(chain):
    other = MarkovChain.fit(_random_tracks(), ChainConfig(clusters=12, order=2, seed=1))
    same = MarkovChain.fit(_random_tracks(), ChainConfig(clusters=12, order=2, seed=0))
    assert same.sha256 == chain.sha256 and len(chain.sha256) == 64
    assert other.sha256 != chain.sha256
    fewer = MarkovChain.fit(_random_tracks()[:-1], ChainConfig(clusters=12, order=2, seed=0))
    assert fewer.sha256 != chain.sha256


def test_save_into_missing_folder(chain, tmp_path):
    with pytest.raises(ChainError, match="does not exist"):
        chain.save(tmp_path / "nope" / "c.npz")


def test_load_errors_name_the_file(chain, tmp_path):
    with pytest.raises(ChainError, match="missing.npz: no such chain file"):
        MarkovChain.load(tmp_path / "missing.npz")
    good = tmp_path / "good.npz"
    chain.save(good)
    data = good.read_bytes()
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(ChainError, match="trunc.npz: truncated or corrupt"):
        MarkovChain.load(trunc)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    with pytest.raises(ChainError, match="junk.npz"):
        MarkovChain.load(junk)
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}
    v1 = tmp_path / "v1.npz"
    np.savez(v1, **{**arrays, "version": np.int64(1)})
    with pytest.raises(ChainError, match="v1.npz: chain file version 1; this synthtraj reads versions 6"):
        MarkovChain.load(v1)
    tampered = tmp_path / "tampered.npz"
    np.savez(tampered, **{**arrays, "centroids": arrays["centroids"] + 1})
    with pytest.raises(ChainError, match="tampered.npz: corrupt"):
        MarkovChain.load(tampered)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ChainError, match="other.npz: not a synthtraj chain file"):
        MarkovChain.load(other)
    assert zipfile.is_zipfile(good)


def test_default_chain_is_embedded_and_cached():
    ch = default_chain()
    assert ch is default_chain()
    assert ch.config.clusters == 80 and ch.config.order == 2 and ch.config.seed == 0
    assert DEFAULT_CHAIN_PATH.stat().st_size < 1_000_000
    assert "kitti_dataset.json" in ch.summary()["sources"]
    assert ch.summary()["split"] == "train" and ch.summary()["classes"] == "vehicles"
    xy = ch.sample(100, 60, np.random.default_rng(0))
    speed = np.linalg.norm(np.diff(xy, axis=1), axis=-1) * 10  # m/s
    assert 0.0 < np.median(speed) < 30.0 and speed.max() < 80.0


def test_window_speeds_are_the_mean_steps_of_real_windows():
    """window_speeds: one value per window of WINDOW points (those of the tracker-noise model), the mean of
    the chain's step lengths over it: a track at 1 m/step gives 1, a standing one 0; the fitted chain carries
    them and edited values are refused."""
    from synthtraj.generator.chain import WINDOW, tracker_noise, window_speeds

    t = np.arange(70.0)
    tracks = [np.stack([np.zeros(70), t], axis=1), np.zeros((65, 2)),
              np.stack([np.zeros(30), t[:30]], axis=1)]
    v = window_speeds(tracks, ChainConfig())
    assert len(v) == len(tracker_noise(tracks).starts) == (70 - WINDOW + 1) + (65 - WINDOW + 1)
    np.testing.assert_allclose(v[: 70 - WINDOW + 1], 1.0, rtol=1e-6)
    assert (v[70 - WINDOW + 1 :] == 0).all()
    chain = default_chain()
    assert len(chain.window_speeds) == len(chain.noise.starts)
    assert 0.2 < np.median(chain.window_speeds) < 0.5  # KITTI train: 3.3 m/s at the median


def test_window_speeds_edited_are_refused(tmp_path):
    chain = MarkovChain.fit(_random_tracks(20), ChainConfig(clusters=5, n_init=1))
    path = tmp_path / "c.npz"
    chain.save(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    assert int(arrays["version"]) == FORMAT_VERSION
    for name, bad in (("window_speeds", arrays["window_speeds"] - 1),
                      ("window_speeds", arrays["window_speeds"][:, None])):
        edited = tmp_path / f"{name}.npz"
        np.savez(edited, **{**arrays, name: bad})
        with pytest.raises(ChainError, match=f"{name}.npz: corrupt chain file"):
            MarkovChain.load(edited)


def test_default_chain_carries_the_tracker_noise_of_kitti_train():
    """The embedded chain's noise model: every KITTI train window, about half of them standing; moving windows
    a few centimetres off their smoothed path, sideways less than along."""
    from synthtraj.generator.regimes import STANDING

    noise = default_chain().noise
    assert len(noise.starts) > 8000 and default_chain().meta["noise_windows"] == len(noise.starts)
    assert 0.3 < (noise.speed < STANDING).mean() < 0.6
    res = noise.residuals(np.flatnonzero(noise.speed >= STANDING)[::10])
    along, across = np.sqrt(np.median(res.reshape(-1, 2) ** 2, axis=0))
    assert 0.003 < across < along < 0.3
