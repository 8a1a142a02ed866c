"""Phone HMMs in numpy: three-state left-to-right models, diagonal Gaussian mixtures.

Two trainers, both from a flat start (every segment split evenly into its
phones and every phone evenly into its states):
- ``train_baum_welch`` (the default): embedded Baum-Welch; each round runs the
  forward-backward algorithm over the concatenated states of each segment's
  phones and re-estimates means, variances, mixture weights and self-loops from
  the expected counts; mixtures grow by splitting.
- ``train``: segmental k-means (Viterbi re-estimation), the hard-decision variant. Segments are the words of a word alignment, so the sentence graph
constrained by the word boundaries is aligned one word at a time; a word's
alternative pronunciations compete on their Viterbi score.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from facecast.errors import FacecastError

N_STATES = 3
VAR_FLOOR = 0.01          # of the global variance, per dimension
NEG = -1e30


@dataclass
class PhoneModels:
    """Every phone's states: mixture weights, means and variances; self-loop log probs."""

    phones: list[str]
    weights: np.ndarray      # (P, S, M)
    means: np.ndarray        # (P, S, M, D)
    variances: np.ndarray    # (P, S, M, D)
    log_stay: np.ndarray     # (P, S)

    @property
    def index(self) -> dict[str, int]:
        return {p: i for i, p in enumerate(self.phones)}

    def state_loglik(self, feats: np.ndarray) -> np.ndarray:
        """(T, P, S) log-likelihood of each frame under each state."""
        P, S, M, D = self.means.shape
        mu = self.means.reshape(-1, D)
        iv = 1.0 / self.variances.reshape(-1, D)
        # log N(x; mu, diag var) = -0.5 (sum log 2 pi var + sum (x - mu)^2 / var)
        const = -0.5 * (np.log(2 * np.pi * self.variances.reshape(-1, D)).sum(axis=1)
                        + (mu * mu * iv).sum(axis=1))
        x = feats.astype(np.float64)
        ll = const[None, :] + x @ (mu * iv).T - 0.5 * (x * x) @ iv.T
        ll = ll.reshape(len(x), P, S, M) + np.log(self.weights + 1e-300)[None]
        return logsumexp(ll, axis=3)


def viterbi(loglik: np.ndarray, log_stay: np.ndarray) -> tuple[np.ndarray, float]:
    """Best left-to-right path through S states over T frames, every state used.

    loglik (T, S); log_stay (S,) the self-loop log probability of each state
    (moving on has log(1 - exp(log_stay))). Returns the state of every frame and
    the path's log score; (None, -inf) when T < S.
    """
    T, S = loglik.shape
    if T < S:
        return None, -np.inf
    log_move = np.log1p(-np.exp(np.minimum(log_stay, -1e-6)))
    delta = np.full(S, NEG)
    delta[0] = loglik[0, 0]
    moved = np.zeros((T, S), dtype=bool)
    for t in range(1, T):
        stay = delta + log_stay
        move = np.concatenate([[NEG], delta[:-1] + log_move[:-1]])
        moved[t] = move > stay
        delta = np.maximum(stay, move) + loglik[t]
    states = np.empty(T, dtype=np.int64)
    s = S - 1
    for t in range(T - 1, -1, -1):
        states[t] = s
        if moved[t, s]:
            s -= 1
    return states, float(delta[S - 1])


def even_states(n_frames: int, n_states: int) -> np.ndarray:
    """Frame-to-state assignment splitting ``n_frames`` evenly over ``n_states``."""
    return np.minimum((np.arange(n_frames) * n_states) // max(n_frames, 1), n_states - 1)


@dataclass
class Segment:
    """One stretch of training features and the pronunciations it may have."""

    feats: np.ndarray                       # (T, D)
    prons: list[tuple[str, ...]]            # alternatives; the first is the flat start's


def align_segment(models: PhoneModels, seg: Segment, loglik: np.ndarray | None = None):
    """(pronunciation, state path as (phone index, state) per frame, score) of ``seg``.

    Falls back to an even split when the segment has fewer frames than states.
    """
    index = models.index
    ll = models.state_loglik(seg.feats) if loglik is None else loglik
    best = None
    for pron in seg.prons:
        ids = np.array([index[p] for p in pron])
        seq_ll = ll[:, ids, :].reshape(len(seg.feats), -1)
        path, score = viterbi(seq_ll, models.log_stay[ids].ravel())
        if path is not None and (best is None or score > best[2]):
            best = (pron, np.stack([ids[path // N_STATES], path % N_STATES], axis=1), score)
    if best is None:
        pron = seg.prons[0]
        ids = np.array([index[p] for p in pron])
        path = even_states(len(seg.feats), len(ids) * N_STATES)
        best = (pron, np.stack([ids[path // N_STATES], path % N_STATES], axis=1), -np.inf)
    return best


def flat_assignments(models_phones: list[str], seg: Segment) -> np.ndarray:
    index = {p: i for i, p in enumerate(models_phones)}
    ids = np.array([index[p] for p in seg.prons[0]])
    path = even_states(len(seg.feats), len(ids) * N_STATES)
    return np.stack([ids[path // N_STATES], path % N_STATES], axis=1)


def reestimate(phones: list[str], segments: list[Segment], assignments: list[np.ndarray],
               n_mix: int, old: PhoneModels | None, rng: np.random.Generator) -> PhoneModels:
    """New models from hard frame-to-state assignments (segmental k-means)."""
    P, S = len(phones), N_STATES
    D = segments[0].feats.shape[1]
    X = np.concatenate([s.feats for s in segments]).astype(np.float64)
    A = np.concatenate(assignments)
    floor = VAR_FLOOR * X.var(axis=0)
    weights = np.full((P, S, n_mix), 1.0 / n_mix)
    means = np.zeros((P, S, n_mix, D))
    variances = np.tile(X.var(axis=0), (P, S, n_mix, 1))
    key = A[:, 0] * S + A[:, 1]
    order = np.argsort(key, kind="stable")
    bounds = np.searchsorted(key[order], np.arange(P * S + 1))
    for k in range(P * S):
        p, s = divmod(k, S)
        x = X[order[bounds[k]:bounds[k + 1]]]
        if len(x) == 0:
            means[p, s] = X.mean(axis=0)
            continue
        if n_mix == 1 or len(x) < 4 * n_mix:
            means[p, s] = x.mean(axis=0)
            variances[p, s] = np.maximum(x.var(axis=0), floor) if len(x) > 1 else X.var(axis=0)
            continue
        # Hard-assign frames to the old mixture's components (or split the mean when
        # growing the mixture), then take each component's moments.
        if old is not None and old.means.shape[2] == n_mix:
            mu, var, w = old.means[p, s], old.variances[p, s], old.weights[p, s]
        else:
            m0, v0 = x.mean(axis=0), np.maximum(x.var(axis=0), floor)
            offsets = 0.2 * np.sqrt(v0) * rng.standard_normal((n_mix, D))
            mu, var, w = m0 + offsets, np.tile(v0, (n_mix, 1)), np.full(n_mix, 1.0 / n_mix)
        for _ in range(3):
            ll = (-0.5 * (np.log(2 * np.pi * var).sum(axis=1)[None]
                          + (((x[:, None, :] - mu[None]) ** 2) / var[None]).sum(axis=2))
                  + np.log(w + 1e-300)[None])
            comp = ll.argmax(axis=1)
            mu, var, w = mu.copy(), var.copy(), w.copy()
            for m in range(n_mix):
                xm = x[comp == m]
                if len(xm) >= 2:
                    mu[m], var[m] = xm.mean(axis=0), np.maximum(xm.var(axis=0), floor)
                w[m] = max(len(xm), 1) / (len(x) + n_mix)
        weights[p, s], means[p, s], variances[p, s] = w / w.sum(), mu, var
    # Self-loops: frames spent in a state against visits to it.
    frames = np.zeros((P, S))
    visits = np.zeros((P, S))
    for a in assignments:
        np.add.at(frames, (a[:, 0], a[:, 1]), 1)
        change = np.ones(len(a), dtype=bool)
        change[1:] = np.any(a[1:] != a[:-1], axis=1)
        np.add.at(visits, (a[change, 0], a[change, 1]), 1)
    stay = np.where(frames > 0, (frames - visits + 0.5) / (frames + 1.0), 0.5)
    return PhoneModels(list(phones), weights, means, np.maximum(variances, floor),
                       np.log(np.clip(stay, 1e-3, 0.999)))


def train(phones: list[str], segments: list[Segment], rounds: int = 6, mix_rounds: int = 3,
          n_mix: int = 2, progress=None, seed: int = 0) -> tuple[PhoneModels, list[float]]:
    """Flat start, ``rounds`` of Viterbi re-estimation with one Gaussian per state, then
    ``mix_rounds`` more with ``n_mix`` components. Returns the models and the mean log
    score per frame after each round (it should rise)."""
    rng = np.random.default_rng(seed)
    assignments = [flat_assignments(phones, s) for s in segments]
    models = reestimate(phones, segments, assignments, 1, None, rng)
    history: list[float] = []
    plan = [1] * rounds + ([n_mix] * mix_rounds if n_mix > 1 else [])
    for r, mix in enumerate(plan):
        total, n = 0.0, 0
        assignments = []
        for seg in segments:
            _pron, path, score = align_segment(models, seg)
            assignments.append(path)
            if np.isfinite(score):
                total += score
                n += len(seg.feats)
        history.append(total / max(n, 1))
        if progress is not None:
            progress(r + 1, len(plan), history[-1])
        models = reestimate(phones, segments, assignments, mix, models, rng)
    return models, history


# --------------------------------------------------------------------------- Baum-Welch


def forward_backward(loglik: np.ndarray, log_stay: np.ndarray):
    """State posteriors of a left-to-right chain that starts in state 0 and ends in the last.

    Returns (gamma (T, S), expected self-loop counts (S,), log likelihood), or
    None when T < S.
    """
    T, S = loglik.shape
    if T < S:
        return None
    log_move = np.log1p(-np.exp(np.minimum(log_stay, -1e-6)))
    alpha = np.full((T, S), NEG)
    alpha[0, 0] = loglik[0, 0]
    for t in range(1, T):
        prev = alpha[t - 1]
        moved = np.concatenate([[NEG], prev[:-1] + log_move[:-1]])
        alpha[t] = np.logaddexp(prev + log_stay, moved) + loglik[t]
    beta = np.full((T, S), NEG)
    beta[-1, -1] = 0.0
    for t in range(T - 2, -1, -1):
        nxt = loglik[t + 1] + beta[t + 1]
        moved = np.concatenate([nxt[1:] + log_move[:-1], [NEG]])
        beta[t] = np.logaddexp(log_stay + nxt, moved)
    total = alpha[-1, -1]
    gamma = np.exp(alpha + beta - total)
    stay = np.exp(alpha[:-1] + log_stay[None, :] + loglik[1:] + beta[1:] - total).sum(axis=0)
    return gamma, stay, float(total)


def baum_welch_round(models: PhoneModels, segments: list[Segment]) -> tuple[PhoneModels, float]:
    """One round of embedded Baum-Welch re-estimation over all segments.

    Each segment is expanded to the states of its best-scoring pronunciation
    (Viterbi under the current models); state and mixture-component posteriors
    accumulate zeroth, first and second moments; self-loops from expected counts.
    """
    P, S, M, D = models.means.shape
    occ = np.zeros((P, S, M))
    sx = np.zeros((P, S, M, D))
    sxx = np.zeros((P, S, M, D))
    stay_n = np.zeros((P, S))
    occ_state = np.zeros((P, S))
    index = models.index
    total, frames = 0.0, 0
    allx = []
    for seg in segments:
        x = seg.feats.astype(np.float64)
        allx.append(x)
        pron, _path, _score = align_segment(models, seg)
        ids = np.array([index[p] for p in pron])
        # Component log-likelihoods of this segment's states: (T, L, S, M)
        mu, var, w = models.means[ids], models.variances[ids], models.weights[ids]
        comp = (-0.5 * (np.log(2 * np.pi * var).sum(axis=-1)[None]
                        + (((x[:, None, None, None, :] - mu[None]) ** 2) / var[None]).sum(axis=-1))
                + np.log(w + 1e-300)[None])
        state_ll = logsumexp(comp, axis=3)                     # (T, L, S)
        fb = forward_backward(state_ll.reshape(len(x), -1), models.log_stay[ids].ravel())
        if fb is None:
            continue
        gamma, stay, ll = fb
        total += ll
        frames += len(x)
        resp = np.exp(comp - state_ll[..., None]) * gamma.reshape(len(x), len(ids), S)[..., None]
        for k, p in enumerate(ids):
            r = resp[:, k]                                      # (T, S, M)
            occ[p] += r.sum(axis=0)
            sx[p] += np.einsum("tsm,td->smd", r, x)
            sxx[p] += np.einsum("tsm,td->smd", r, x * x)
        g = gamma.reshape(len(x), len(ids), S).sum(axis=0)
        np.add.at(occ_state, ids, g)
        np.add.at(stay_n, ids, stay.reshape(len(ids), S))
    X = np.concatenate(allx)
    floor = VAR_FLOOR * X.var(axis=0)
    safe = np.maximum(occ, 1e-8)[..., None]
    means = np.where(occ[..., None] > 1.0, sx / safe, models.means)
    variances = np.where(occ[..., None] > 2.0, np.maximum(sxx / safe - means ** 2, floor), models.variances)
    weights = np.where(occ_state[..., None] > 1.0, occ / np.maximum(occ.sum(axis=2, keepdims=True), 1e-8),
                       models.weights)
    stay_p = np.where(occ_state > 1.0, stay_n / np.maximum(occ_state, 1e-8), np.exp(models.log_stay))
    new = PhoneModels(models.phones, weights, means, variances, np.log(np.clip(stay_p, 1e-3, 0.999)))
    return new, total / max(frames, 1)


def split_mixtures(models: PhoneModels, n_mix: int, rng: np.random.Generator) -> PhoneModels:
    """Grow every state to ``n_mix`` components by perturbing copies of its mean."""
    P, S, M, D = models.means.shape
    if n_mix <= M:
        return models
    reps = -(-n_mix // M)
    means = np.repeat(models.means, reps, axis=2)[:, :, :n_mix]
    variances = np.repeat(models.variances, reps, axis=2)[:, :, :n_mix]
    means = means + 0.2 * np.sqrt(variances) * rng.standard_normal(means.shape)
    weights = np.full((P, S, n_mix), 1.0 / n_mix)
    return PhoneModels(models.phones, weights, means, variances, models.log_stay)


def train_baum_welch(phones: list[str], segments: list[Segment], rounds: int = 6,
                     mix_rounds: int = 4, n_mix: int = 2, progress=None,
                     seed: int = 0) -> tuple[PhoneModels, list[float]]:
    """Flat start (even split), ``rounds`` of embedded Baum-Welch with one Gaussian per
    state, then ``mix_rounds`` with ``n_mix`` components. Returns the models and the
    mean log likelihood per frame of each round (it should rise within each stage)."""
    rng = np.random.default_rng(seed)
    models = reestimate(phones, segments, [flat_assignments(phones, s) for s in segments], 1, None, rng)
    history: list[float] = []
    plan = [1] * rounds + ([n_mix] * mix_rounds if n_mix > 1 else [])
    for r, mix in enumerate(plan):
        models = split_mixtures(models, mix, rng)
        models, score = baum_welch_round(models, segments)
        history.append(score)
        if progress is not None:
            progress(r + 1, len(plan), score)
    return models, history


# --------------------------------------------------------------------------- files

HMM_FORMAT = "facecast-phone-hmms"
HMM_VERSION = 1


class HMMFileError(FacecastError, ValueError):
    """A phone-HMM file cannot be used; the message names the file and the field."""


def save_models(models: PhoneModels, path) -> None:
    """``models`` as an .npz of plain arrays (no pickle), written through a temporary file."""
    from pathlib import Path

    path = Path(path)
    from facecast.files import atomic_write
    with atomic_write(path) as f:       # an exclusive temporary file beside it, then renamed
        np.savez(f, format=np.array(HMM_FORMAT), version=np.array(HMM_VERSION),
                 phones=np.array(models.phones), weights=models.weights, means=models.means,
                 variances=models.variances, log_stay=models.log_stay)


def load_models(path) -> PhoneModels:
    """The phone HMMs saved by ``save_models``; HMMFileError naming what is wrong."""
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise HMMFileError(f"{path}: not a readable phone-HMM file ({e})") from None

    def need(ok: bool, what: str) -> None:
        if not ok:
            raise HMMFileError(f"{path}: {what}")

    for key in ("format", "version", "phones", "weights", "means", "variances", "log_stay"):
        need(key in a, f"field {key!r} missing")
    need(str(a["format"]) == HMM_FORMAT, f"field 'format' is {str(a['format'])!r}, not {HMM_FORMAT!r}")
    need(int(a["version"]) == HMM_VERSION, f"field 'version' is {a['version']}, this facecast reads {HMM_VERSION}")
    phones = [str(p) for p in a["phones"].reshape(-1)]
    w, mu, var, stay = a["weights"], a["means"], a["variances"], a["log_stay"]
    need(mu.ndim == 4 and mu.shape[0] == len(phones) and mu.shape[1] == N_STATES,
         f"field 'means' has shape {mu.shape}, expected ({len(phones)}, {N_STATES}, M, D)")
    need(var.shape == mu.shape, f"field 'variances' has shape {var.shape}, expected {mu.shape}")
    need(w.shape == mu.shape[:3], f"field 'weights' has shape {w.shape}, expected {mu.shape[:3]}")
    need(stay.shape == mu.shape[:2], f"field 'log_stay' has shape {stay.shape}, expected {mu.shape[:2]}")
    for name, x in (("weights", w), ("means", mu), ("variances", var), ("log_stay", stay)):
        need(x.dtype.kind == "f" and bool(np.all(np.isfinite(x))), f"field {name!r}: not finite floats")
    need(bool(np.all(var > 0)), "field 'variances': not all positive")
    need(bool(np.all(w >= 0)) and np.allclose(w.sum(axis=2), 1.0, atol=1e-6),
         "field 'weights': each state's mixture weights must be >= 0 and sum to 1")
    need(bool(np.all(stay <= 0)), "field 'log_stay': self-loop log probabilities must be <= 0")
    need(len(set(phones)) == len(phones), "field 'phones': repeated phone")
    return PhoneModels(phones, w.astype(np.float64), mu.astype(np.float64),
                       var.astype(np.float64), stay.astype(np.float64))
