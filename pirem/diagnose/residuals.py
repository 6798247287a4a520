r"""Residual analysis of the corrected model, as system identification does it (Ljung, *System
Identification*, 2nd ed., sec. 16.6; MATLAB's ``resid``): is anything left in the one-step
residual that a model could predict?

For each velocity coordinate, the residual e_k (each recording's mean removed) has the
autocorrelation rho_e(l) = sum_k e_k e_{k+l} / sum_k e_k^2 (pooled over recordings, pairs within
one) and the cross-correlation with each actuator's input c, rho_ec(l) = sum_k e_{k+l} c_k /
sqrt(sum e^2 sum c^2), l >= 0 (the residual after the input). A model that leaves nothing out
leaves measurement noise only; with noise n on both ends of a transition the residual is
e_k ~ n_{k+1} - A n_k, white beyond lag 1 (rho_e(1) ~ -0.5), so the portmanteau statistic
(Ljung-Box) over lags 2..L,

    Q = N (N + 2) sum_{l=2}^{L} rho_e(l)^2 / (N - l) / (1 + 2 rho_e(1)^2)    ~ chi^2(L - 1),

divided by Bartlett's factor 1 + 2 rho_e(1)^2 (the variance of an MA(1) series' sample
autocorrelations), and its cross-correlation analogue over lags 0..L, divided by
1 + 2 rho_e(1) rho_c(1) (~ chi^2(L + 1)), test it, with N the number of residual samples.
A coordinate whose p-value is below ``P_MIN`` (Bonferroni over coordinates and tests) has
structure left: a periodic disturbance, a force of the state the vocabulary has no law for.
The dominant lag and the periodogram's peak frequency say what it looks like.

A force of the *position* that the vocabulary has no law for (a cogging force of a few
centimetres' period, met at 1 m/s) can look white in time: aliased past the sampling rate, its
one-step residual has no autocorrelation to speak of. Ordered by a joint's position instead, the
residuals of neighbouring positions share it. So each coordinate's residual is also sorted by
each joint's position (the step's midpoint), and the correlations rho_q(l) of the l-th
neighbours in that order, l = 1..L, are taken over the pairs at least ``STATE_MIN_SEP`` samples
apart in time (or in different recordings: the noise's own MA(1) correlation stays out), n_l of
them; noise alone gives Q_q = sum_l n_l rho_q(l)^2 ~ chi^2(L), and the share is the mean of
rho_q(l), the part of the residual's variance that is a function of that position. On seed
4800's recordings: Q_q = 2095 for a cogging force on the cart (share 0.13) that every other test
passed, 15-33 on the six draws with nothing hidden.
"""
from __future__ import annotations

import numpy as np
from scipy.stats import chi2

MAX_LAG = 20          # lags tested (the residual's first MAX_LAG sample periods)
P_MIN = 1e-4          # the family-wise p-value below which structure is reported
SHARE_MIN = 0.02      # ... and only if the predictable part (the sum of the squared correlations
#                       tested) is at least this share of the residual's variance
STATE_MIN_SEP = 10    # samples: position-neighbours closer than this in time are not compared


def _pooled(res: np.ndarray, traj: np.ndarray, other: np.ndarray | None, max_lag: int) -> np.ndarray:
    """(max_lag + 1,) the pooled correlation at lags 0..max_lag of res with ``other`` (None: itself)."""
    num, ss_a, ss_b = np.zeros(max_lag + 1), 0.0, 0.0
    for i in np.unique(traj):
        a = res[traj == i] - res[traj == i].mean()
        b = a if other is None else other[traj == i] - other[traj == i].mean()
        ss_a += float(a @ a)
        ss_b += float(b @ b)
        for lag in range(min(max_lag + 1, len(a))):
            num[lag] += float(a[lag:] @ b[:len(b) - lag])
    return num / max(np.sqrt(ss_a * ss_b), 1e-300)


def ljung_box(rho: np.ndarray, n: int, lags) -> float:
    lags = np.asarray(list(lags))
    return float(n * (n + 2) * np.sum(rho[lags] ** 2 / (n - lags)))


def state_test(res: np.ndarray, q: np.ndarray, traj: np.ndarray, step: np.ndarray,
               max_lag: int = MAX_LAG) -> tuple[float, float, float]:
    """(Q_q, its p-value, the share) of the residual ``res`` ordered by the position ``q``: the
    correlations of l-th neighbours in that order (l = 1..max_lag) over the pairs at least
    :data:`STATE_MIN_SEP` samples apart in time (``step``: the sample's index in its recording
    ``traj``). The share is the mean correlation (floored at 0)."""
    order = np.argsort(q, kind="stable")
    e = res[order] - res.mean()
    tj, k = traj[order], step[order]
    var = float(e @ e) / max(len(e), 1)
    rho, n = np.zeros(max_lag), np.zeros(max_lag)
    for lag in range(1, min(max_lag, len(e) - 1) + 1):
        far = (tj[lag:] != tj[:-lag]) | (np.abs(k[lag:] - k[:-lag]) >= STATE_MIN_SEP)
        if far.any():
            rho[lag - 1] = float(np.mean(e[lag:][far] * e[:-lag][far])) / max(var, 1e-300)
            n[lag - 1] = far.sum()
    q_stat = float(np.sum(n * rho ** 2))
    return q_stat, float(chi2.sf(q_stat, max_lag)), float(max(0.0, rho.mean()))


def dominant_frequency(res: np.ndarray, traj: np.ndarray, dt: float) -> float:
    """The peak (Hz) of the recordings' mean periodogram of the residual (0 Hz left out)."""
    from scipy.signal import periodogram  # scipy.signal takes ~1 s to import: only where it is drawn on
    n = min(int(np.sum(traj == i)) for i in np.unique(traj))
    power = np.zeros(n // 2 + 1)
    for i in np.unique(traj):
        f, p = periodogram(res[traj == i][:n], fs=1.0 / dt, detrend="constant")
        power += p
    return float(f[1 + int(np.argmax(power[1:]))]) if len(f) > 1 else 0.0


def analysis(prob, tr, resid_vel: np.ndarray, aside: np.ndarray | None = None) -> list[dict]:
    """Per velocity coordinate of the corrected model's one-step residual (n, n_joints): the
    autocorrelation (lags 0..MAX_LAG), its Ljung-Box Q over lags 2..MAX_LAG and p-value, the
    cross-correlation with each actuator's input and its Q and p-value, the 95 % bound
    1.96 / sqrt(N), and, where structure is left (:data:`P_MIN`), its dominant lag and frequency.
    ``aside``: (n,) transitions whose residual is set to its recording's mean (a saturated
    actuator's: the lags stay in time)."""
    if aside is not None and aside.any():
        resid_vel = resid_vel.copy()
        for i in np.unique(tr.traj):
            m = tr.traj == i
            if (m & ~aside).any():
                resid_vel[m & aside] = resid_vel[m & ~aside].mean(axis=0)
    dt = float(np.median(tr.dt))
    n_tests = len(prob.joints) * (2 + len(prob.joints))   # time, input, each joint's position
    step = np.concatenate([np.arange(int(np.sum(tr.traj == i))) for i in np.unique(tr.traj)])
    out = []
    inputs = {a or "u": prob.actuator_input(tr.u, a) for a in prob.actuators}
    for j, joint in enumerate(prob.joints):
        e = resid_vel[:, j]
        n = len(e)
        rho = _pooled(e, tr.traj, None, MAX_LAG)
        # Bartlett: an MA(1) residual's sample autocorrelations beyond lag 1 have variance
        # (1 + 2 rho_1^2) / N, not 1 / N (1.5 / N for the noise's rho_1 = -0.5)
        q = ljung_box(rho, n, range(2, MAX_LAG + 1)) / (1.0 + 2.0 * rho[1] ** 2)
        p = float(chi2.sf(q, MAX_LAG - 1))
        cross = {}
        for name, c in inputs.items():
            if np.ptp(c) == 0:
                continue
            r = _pooled(e, tr.traj, c, MAX_LAG)   # e_{k+l} c_k: res shifted against the input
            # Bartlett: var r_ec(l) = (1 + 2 rho_e(1) rho_c(1)) / N for an MA(1) residual
            rho_c = _pooled(c, tr.traj, None, 1)[1]
            # (floored at 0.25: for a smooth input the factor is a small difference of estimates,
            # 1 - 0.93 for a command held 0.1-0.6 s, and the test is left conservative there)
            qc = ljung_box(r, n, range(0, MAX_LAG + 1)) / max(1.0 + 2.0 * rho[1] * rho_c, 0.25)
            cross[name] = {"ccf": [float(v) for v in r], "q": qc, "p_value": float(chi2.sf(qc, MAX_LAG + 1)),
                           "predictable_share": float(np.sum(r ** 2))}
        by_state = {}
        for other, i in zip(prob.joints, prob.pos_idx):
            if other in prob.still or np.ptp(tr.xm[:, i]) == 0:
                continue
            qq, pq, sq = state_test(e, tr.xm[:, i], tr.traj, step)
            by_state[prob.model.position_of(other)] = {"q": qq, "p_value": pq, "share": sq}
        # the predictable share: what the autocorrelations beyond lag 1 explain of the variance
        share = float(np.sum(rho[2:] ** 2))
        entry = {"coordinate": prob.model.velocity_of(joint), "n": n, "acf": [float(v) for v in rho],
                 "bound_95": 1.96 / np.sqrt(n), "ljung_box_q": q, "lags": [2, MAX_LAG], "p_value": p,
                 "cross": cross, "by_position": by_state, "predictable_share": share}
        # structure: a test fails (Bonferroni over coordinates and tests) and what it finds is a
        # share of the residual worth a model (with thousands of samples a p-value alone flags
        # structure far below what any correction could use)
        floor = max(SHARE_MIN, 3.0 * (MAX_LAG + 1) / n)   # noise alone gives ~(lags tested) / N
        strong = {k: c for k, c in cross.items() if c["p_value"] * n_tests < P_MIN
                  and c["predictable_share"] >= floor}
        worst_cross = min((c["p_value"] for c in strong.values()), default=1.0)
        of_state = {k: c for k, c in by_state.items() if c["p_value"] * n_tests < P_MIN and c["share"] >= SHARE_MIN}
        if (p * n_tests < P_MIN and share >= floor) or strong or of_state:
            lag = 2 + int(np.argmax(np.abs(rho[2:])))
            strongest = min(strong, key=lambda k: strong[k]["p_value"]) if worst_cross < p else None
            entry["structure"] = {"dominant_lag_s": lag * dt, "with_input": strongest,
                                  "with_position": max(of_state, key=lambda k: of_state[k]["q"]) if of_state else None,
                                  "in_time": bool(p * n_tests < P_MIN and share >= floor),
                                  "dominant_frequency_hz": dominant_frequency(e, tr.traj, dt)}
        out.append(entry)
    return out


def unexplained(prob, entries: list[dict]) -> list[dict]:
    """report.json's ``unexplained`` entries of the coordinates with structure left."""
    out = []
    for e in entries:
        s = e.get("structure")
        if not s:
            continue
        joint = next(j for j in prob.joints if prob.model.velocity_of(j) == e["coordinate"])
        with_input = f", correlated with the input of {s['with_input']}" if s["with_input"] else ""
        pos = s.get("with_position")
        if pos is not None and not s.get("in_time", True) and not s["with_input"]:
            st = e["by_position"][pos]
            test, why = "by_position", (
                f"the one-step residual on {e['coordinate']} is a function of {pos}: ordered by {pos}, "
                f"neighbours correlate {st['share']:.2f} (Q = {st['q']:.0f} over {MAX_LAG} neighbours, noise "
                f"alone: ~{MAX_LAG}), white in time (a force of the position the vocabulary has no law for)")
        else:
            test, why = "ljung_box", (
                f"the one-step residual on {e['coordinate']} is not noise: Ljung-Box Q = {e['ljung_box_q']:.0f} "
                f"over lags {e['lags'][0]}-{e['lags'][1]} (noise alone: ~{e['lags'][1] - 1}), "
                f"strongest at {s['dominant_frequency_hz']:.3g} Hz{with_input}"
                + (f", and a function of {pos}" if pos else ""))
        out.append({"coordinate": prob.model.position_of(joint), "test": test,
                    "ljung_box_q": e["ljung_box_q"], "p_value": e["p_value"],
                    "dominant_lag_s": s["dominant_lag_s"], "dominant_frequency_hz": s["dominant_frequency_hz"],
                    **({"with_position": pos} if pos else {}),
                    "model": "residual GP (no named effect fits it)", "why": why})
    return out
