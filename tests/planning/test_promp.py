"""ProMPs (section IV-D): fitting, Gaussian conditioning, sampling, scoring, the library."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from bimacs_pipeline.errors import FormatVersionError
from taskgraph_models.planning import Conditioning, ProMP, ProMPLibrary

D, K, SIGMA_Y = 3, 6, 1e-4


def _demos(n: int = 8, seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Demos of different lengths: dim 1 = 2 * dim 0 (correlated), dim 2 independent."""
    rng = np.random.default_rng(seed)
    Ts, Ys = [], []
    for _ in range(n):
        m = int(rng.integers(30, 50))
        T = np.linspace(0.0, rng.uniform(1.0, 3.0), m)
        z = T / T[-1]
        y0 = rng.normal(1.0, 0.2) * np.sin(np.pi * z) + rng.normal(0.0, 0.3) * z
        y2 = rng.normal(0.0, 0.3) + 0.5 * z
        Ts.append(T)
        Ys.append(np.stack([y0, 2 * y0 + 0.01 * rng.normal(size=m), y2], axis=1))
    return Ts, Ys


@pytest.fixture(scope="module")
def promp() -> ProMP:
    return ProMP(D, K, sigma_y=SIGMA_Y).imitate(*_demos())


def _basis_row(t: float, width: float) -> np.ndarray:
    """The normalised RBF at phase t, written out independently of the package."""
    b = np.exp(-((t - np.linspace(0, 1, K)) ** 2) / (2 * width**2))
    return b / b.sum()


def test_shapes_and_phase_normalisation(promp: ProMP) -> None:
    T = np.linspace(3.0, 7.0, 11)  # any time range maps to z in [0, 1]
    assert promp.mean_trajectory(T).shape == (11, D)
    np.testing.assert_allclose(
        promp.mean_trajectory(T), promp.mean_trajectory(np.linspace(0, 1, 11))
    )
    assert promp.cov_trajectory(T).shape == (11 * D, 11 * D)
    np.testing.assert_allclose(
        promp.var_trajectory(T), np.diag(promp.cov_trajectory(T)).reshape(D, 11).T, atol=1e-12
    )  # fmt: skip
    assert promp.n_demos == 8


def test_same_shape_at_different_rates_recovers_the_shape() -> None:
    Ts = [np.linspace(0, d, n) for d, n in ((1.0, 20), (2.0, 35), (0.5, 50))]
    Ys = [np.stack([np.sin(np.pi * T / T[-1])] * 2, axis=1) for T in Ts]
    p = ProMP(2, 12).imitate(Ts, Ys)
    z = np.linspace(0, 1, 9)
    np.testing.assert_allclose(
        p.mean_trajectory(z), np.stack([np.sin(np.pi * z)] * 2, 1), atol=0.01
    )


def test_conditioning_matches_textbook_schur_complement(promp: ProMP) -> None:
    """Joint Gaussian of w and y = H w + eps; condition on y (dims 0 and 2 at t = 0.4)."""
    t, dims, y, S_star = 0.4, [0, 2], np.array([0.7, -0.2]), np.diag([1e-3, 2e-3])
    H = np.zeros((2, D * K))
    for r, d in enumerate(dims):
        H[r, d * K : (d + 1) * K] = _basis_row(t, promp.basis_width)
    mu, S = promp.weight_mean, promp.weight_cov
    S_wy, S_yy = S @ H.T, H @ S @ H.T + S_star  # cross and observation blocks
    mean = mu + S_wy @ np.linalg.solve(S_yy, y - H @ mu)
    cov = S - S_wy @ np.linalg.solve(S_yy, S_wy.T)
    new = promp.condition_position(y, t, dims, cov=S_star)
    assert new is not promp
    np.testing.assert_allclose(new.weight_mean, mean, atol=1e-9)
    np.testing.assert_allclose(new.weight_cov, cov, atol=1e-10)
    np.testing.assert_array_equal(promp.weight_mean, mu)  # the original is untouched


def test_via_point_passes_and_variance_shrinks(promp: ProMP) -> None:
    t, y = 0.7, np.array([0.5, 1.0, 0.8])  # off the demos' mean, keeping dim 1 = 2 * dim 0
    new = promp.condition_position(y, t)
    np.testing.assert_allclose(
        new.mean_trajectory([t], normalize=False)[0], y, atol=3 * np.sqrt(SIGMA_Y)
    )
    before = promp.var_trajectory([t], normalize=False)[0]
    after = new.var_trajectory([t], normalize=False)[0]
    assert (after < before).all() and (after <= SIGMA_Y).all()


def test_subset_conditioning_moves_unobserved_dims_via_cross_covariance(promp: ProMP) -> None:
    z = np.linspace(0, 1, 5)
    v = 1.6  # dim 0 at the end; the demos say dim 1 = 2 * dim 0
    new = promp.condition_position([v], 1.0, dims=[0])
    end = new.mean_trajectory([1.0], normalize=False)[0]
    assert end[0] == pytest.approx(v, abs=0.03) and end[1] == pytest.approx(2 * v, abs=0.06)
    # the same update in trajectory space: m_u + C_uo C_oo^-1 (v - m_o)
    C = promp.cov_trajectory(z, normalize=False)
    m = promp.mean_trajectory(z, normalize=False).T.ravel()  # dim-major
    o = 0 * 5 + 4  # dim 0 at z = 1
    expect = m + C[:, o] / (C[o, o] + SIGMA_Y) * (v - m[o])
    np.testing.assert_allclose(new.mean_trajectory(z, normalize=False).T.ravel(), expect, atol=1e-8)


def test_sampling_statistics(promp: ProMP) -> None:
    z = np.linspace(0, 1, 4)
    Y = promp.sample_trajectories(z, 4000, np.random.default_rng(0), normalize=False)
    assert Y.shape == (4000, 4, D)
    sd = np.sqrt(promp.var_trajectory(z, normalize=False))
    mean = promp.mean_trajectory(z, normalize=False)
    np.testing.assert_allclose(Y.mean(0), mean, atol=4 * sd.max() / np.sqrt(4000))
    flat = Y.transpose(0, 2, 1).reshape(4000, -1)  # dim-major (n, D*T)
    np.testing.assert_allclose(np.cov(flat.T), promp.cov_trajectory(z, normalize=False), atol=0.01)
    again = promp.sample_trajectories(z, 3, np.random.default_rng(0), normalize=False)
    # the same draws: equal up to the last bits a batch of 3 and of 4000 round differently in
    # (the BLAS blocking of the product with the factor)
    np.testing.assert_allclose(again, Y[:3], rtol=1e-12, atol=1e-15)


def test_scores_against_scipy(promp: ProMP) -> None:
    z, dims = np.linspace(0, 1, 4), [0, 1]
    mean = promp.mean_trajectory(z, normalize=False)[:, dims]
    shifted = mean + 0.1
    assert promp.mahalanobis(mean, z, dims, normalize=False) == pytest.approx(0.0, abs=1e-9)
    assert promp.mahalanobis(shifted, z, dims, False) > promp.mahalanobis(mean, z, dims, False)
    assert promp.log_likelihood(shifted, z, dims, False) < promp.log_likelihood(
        mean, z, dims, False
    )
    C = promp.cov_trajectory(z, normalize=False, noise=True)
    rows = np.r_[0:4, 4:8]  # dims 0 and 1, dim-major
    mvn = multivariate_normal(mean.T.ravel(), C[np.ix_(rows, rows)])
    x = shifted.T.ravel()
    assert promp.log_likelihood(shifted, z, dims, False) == pytest.approx(mvn.logpdf(x), rel=1e-8)
    r = x - mean.T.ravel()
    d2 = r @ np.linalg.solve(C[np.ix_(rows, rows)], r)
    assert promp.mahalanobis(shifted, z, dims, False) == pytest.approx(np.sqrt(d2), rel=1e-8)
    # an estimate's own error variance widens the distribution: C + extra_var I
    Cw = C[np.ix_(rows, rows)] + 0.05**2 * np.eye(len(rows))
    d2w = r @ np.linalg.solve(Cw, r)
    wide = promp.mahalanobis(shifted, z, dims, False, extra_var=0.05**2)
    assert wide == pytest.approx(np.sqrt(d2w), rel=1e-8) and wide < np.sqrt(d2)


def test_singular_covariance_gets_jitter() -> None:
    Ts, Ys = _demos(1)
    p = ProMP(D, K, sigma_w=0.0, sigma_y=0.0).imitate(Ts, Ys)  # Sigma_w = 0, Sigma_y = 0
    z = np.linspace(0, 1, 6)
    assert np.isfinite(p.log_likelihood(p.mean_trajectory(z, False) + 0.01, z, normalize=False))


def test_dict_round_trip_and_version(promp: ProMP) -> None:
    d = json.loads(json.dumps(promp.to_dict()))
    back = ProMP.from_dict(d)
    z = np.linspace(0, 1, 7)
    np.testing.assert_array_equal(back.mean_trajectory(z), promp.mean_trajectory(z))
    np.testing.assert_array_equal(back.weight_cov, promp.weight_cov)
    assert back.basis_width == promp.basis_width and back.sigma_y.tolist() == [SIGMA_Y] * D
    with pytest.raises(FormatVersionError, match="version 99"):
        ProMP.from_dict({**d, "format_version": 99})


def test_matches_movement_primitives() -> None:
    mp = pytest.importorskip("movement_primitives.promp")
    Kmp = 10
    width = np.sqrt(-1.0 / (8 * Kmp**2 * np.log(0.7)))  # their RBF width (overlap 0.7)
    Ts, Ys = _demos()
    ours = ProMP(D, Kmp, basis_width=width, sigma_y=SIGMA_Y).imitate(Ts, Ys)
    theirs = mp.ProMP(D, Kmp).from_weight_distribution(ours.weight_mean, ours.weight_cov)
    T = np.linspace(0, 1, 15)
    np.testing.assert_allclose(
        theirs.mean_trajectory(T.copy()), ours.mean_trajectory(T), atol=1e-12
    )
    np.testing.assert_allclose(theirs.cov_trajectory(T.copy()), ours.cov_trajectory(T), atol=1e-12)
    y, S = np.array([0.3, 0.5, 0.1]), 1e-4 * np.eye(D)
    a, b = theirs.condition_position(y, S, t=0.4), ours.condition_position(y, 0.4, cov=S)
    np.testing.assert_allclose(a.mean_trajectory(T.copy()), b.mean_trajectory(T), atol=1e-8)
    np.testing.assert_allclose(a.weight_cov, b.weight_cov, atol=1e-8)
    em = mp.ProMP(D, Kmp)  # their EM fit (Lazaric & Ghavamzadeh) vs our ridge + ML moments
    em.imitate([t.copy() for t in Ts], Ys)
    np.testing.assert_allclose(em.mean_trajectory(T.copy()), ours.mean_trajectory(T), atol=0.05)


# ------------------------------------------------------------------------- the library
def _library_demos(seed: int = 0) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    rng = np.random.default_rng(seed)
    demos: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for action, goal in (("approach", 1.0), ("lift", 0.3)):
        pairs = []
        for _ in range(5):
            T = np.linspace(0, 1, int(rng.integers(20, 30)))
            start, end = rng.normal(0, 0.1, 7), goal + rng.normal(0, 0.1, 7)
            pairs.append((T, start + (end - start) * T[:, None]))  # (T, 7) straight line
        demos[action] = pairs
    return demos


@pytest.fixture(scope="module")
def library() -> ProMPLibrary:
    return ProMPLibrary(7, 5, sigma_y=1e-4).fit(_library_demos())


def test_library_round_trip(library: ProMPLibrary, tmp_path) -> None:
    path = library.save(tmp_path / "promps.json")
    back = ProMPLibrary.load(path)
    assert back.actions() == library.actions() == ["approach", "lift"]
    assert "approach" in back and "pour" not in back
    z = np.linspace(0, 1, 5)
    for a in back.actions():
        np.testing.assert_array_equal(back[a].mean_trajectory(z), library[a].mean_trajectory(z))
    assert back.conditioning == library.conditioning
    bad = json.loads(path.read_text()) | {"format_version": 0}
    (tmp_path / "old.json").write_text(json.dumps(bad))
    with pytest.raises(FormatVersionError, match=r"old\.json.*version 0"):
        ProMPLibrary.load(tmp_path / "old.json")


def test_library_missing_and_unknown_actions(library: ProMPLibrary) -> None:
    with pytest.raises(KeyError, match="'pour'"):
        library["pour"]
    with pytest.raises(KeyError, match="'pour'"):
        library.condition_on_target("pour", np.zeros(3))
    with pytest.raises(KeyError, match="'juggle'"):
        ProMPLibrary(7, 5).fit({"juggle": _library_demos()["lift"]})


def test_condition_on_target_uses_the_table(library: ProMPLibrary) -> None:
    start, target = np.full(7, 0.05), np.array([0.8, 1.2, 0.9])
    approach = library.condition_on_target("approach", target, start_state=start)
    ends = approach.mean_trajectory([0.0, 1.0], normalize=False)
    np.testing.assert_allclose(ends[1, :3], target, atol=0.03)  # end pinned to the target
    np.testing.assert_allclose(ends[0], start, atol=0.03)  # start pinned to the state
    other = library.condition_on_target("approach", target + 0.2).mean_trajectory([1.0], False)
    np.testing.assert_allclose(other[0, :3], target + 0.2, atol=0.03)
    goal = np.array([0.4, 0.2, 0.35])  # within the lift demonstrations' spread of ends
    lift = library.condition_on_target("lift", goal, start_state=start)  # every action
    np.testing.assert_allclose(lift.mean_trajectory([1.0], False)[0, :3], goal, atol=0.03)
    no_goal = library.condition_on_target("lift", None, start)  # no goal known: start only
    assert np.linalg.norm(no_goal.mean_trajectory([1.0], False)[0, :3] - goal) > 0.05
    custom = ProMPLibrary(7, 5, {"lift": Conditioning(start=True, end=False)})
    custom.promps = library.promps
    lift = custom.condition_on_target("lift", target, start_state=start)  # target ignored
    np.testing.assert_allclose(
        lift.mean_trajectory([1.0], False),
        custom.condition_on_target("lift", None, start).mean_trajectory([1.0], False),
    )
