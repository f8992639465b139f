"""Compiled per-pixel kernels of the DVS emulator (numba, cached on disk).

`crossings_pass` advances every pixel by one interval. It works in cache-sized chunks: a
branch-free loop over the chunk (vectorised by LLVM) applies the low-pass and the leak and
flags the pixels whose D reaches a threshold; the flagged pixels are listed, their values
gathered into contiguous scratch, the crossing arithmetic (count, first crossing, spacing,
refractory) runs over that scratch vectorised, and the results are scattered back (reference,
last-event time, counts). The event path (`emit_sorted`) then writes the listed crossings
sorted by time with a counting sort; the counts path has its counts already. Both outputs
come from the same pass, so they cannot drift apart.

Exactness: the arithmetic replays the previous numpy implementation operation by operation,
in the same precisions (float32 for levels and event times, float64 for the crossing
geometry), so events are bit-identical to it. Every constant is cast explicitly: in numba a
float32 combined with a Python float literal is promoted to float64, unlike numpy's weak
scalars. No fastmath: fused multiply-adds or reassociation would change the last bits.
error_model="numpy": division by zero gives inf/nan as in numpy instead of raising, which
also lets the division loops vectorise.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Lowpass modes of crossings_pass
LOWPASS_OFF, LOWPASS_UNIFORM, LOWPASS_PER_PIXEL = 0, 1, 2
# Relative slack on threshold comparisons, so that +C then −C cancels exactly despite
# float32 rounding (v2e rounds log values to 1e-8 for the same reason): a pixel fires at
# |D| >= C·(1 − tol), and its count is floor(|D|/C + tol).
COUNT_TOL = 1e-5
# Pixels per chunk of crossings_pass (a multiple of 8): its slices of the ~8 per-pixel arrays
# stay in the L1/L2 cache between the flagging loop and the crossing arithmetic.
_CHUNK = 4096


@njit(cache=True, error_model="numpy", inline="always")
def _crossings(d, lp_prev, ref_start, theta):
    """Crossings of one firing pixel: (count n, first crossing τ, spacing), τ as a fraction
    of the interval, float64. Branch-free, so that a loop over pixels vectorises.

    d: D at the interval's end (float32); ref_start: the reference before this step's leak
    (float64); theta: signed threshold (float32).
    """
    n = np.int64(np.floor(d * (np.float32(1.0) / theta) + np.float32(COUNT_TOL)))
    a = np.float64(lp_prev) - ref_start
    slope = np.float64(d) - a
    slope = np.float64(theta) if abs(slope) < 1e-12 else slope  # guards the tolerance corner
    spacing = np.float64(theta) / slope  # between successive crossings, > 0
    tau_first = (np.float64(theta) - a) / slope  # crossing j at tau_first + (j - 1)·spacing
    return n, tau_first, spacing


@njit(cache=True, error_model="numpy", inline="always")
def _refractory(n, tau_first, spacing, since_last_us, refractory_us, dt_us):
    """Drop the crossings inside the dead time: (kept, first kept τ, spacing of kept ones).

    The first kept crossing is the first at least refractory_us after the last event, then
    every k-th. Written so that NaN propagates as through np.maximum; floor((n − j0)/k) is
    exact in float64 since j0, k and n are whole and n < 2^53.
    """
    spacing_us = spacing * np.float64(dt_us)
    lead_us = np.float64(since_last_us) + np.float64(refractory_us) - tau_first * np.float64(dt_us)
    j0 = np.ceil(lead_us / spacing_us - 1e-9) + 1.0
    j0 = 1.0 if j0 < 1.0 else j0
    k = np.ceil(np.float64(refractory_us) / spacing_us - 1e-9)
    k = 1.0 if k < 1.0 else k
    n_f = np.float64(n)
    kept = np.int64(np.floor((n_f - j0) / k) + 1.0) if j0 <= n_f else np.int64(0)
    return kept, tau_first + (j0 - 1.0) * spacing, spacing * k


@njit(cache=True, error_model="numpy", inline="always")
def _offset_us(tau_first, spacing, rank, dt_f32):
    """µs offset into the interval of crossing `rank` (0-based), in [1, dt_us]."""
    c = np.ceil((tau_first + np.float32(rank) * spacing) * dt_f32)
    if c < np.float32(1.0):
        c = np.float32(1.0)
    elif c > dt_f32:
        c = dt_f32
    return np.int64(c)


@njit(cache=True, error_model="numpy", inline="always")
def _leak_and_test(i, lp_new, ref, leak, leak_dt, pos_threshold, neg_threshold, fire_scale, fires):
    r = ref[i] - leak[i] * leak_dt
    ref[i] = r
    d = lp_new - r
    fires[i] = (d >= pos_threshold[i] * fire_scale) | (d <= -neg_threshold[i] * fire_scale)


@njit(cache=True, error_model="numpy", inline="always")
def _flag_firing(
    lowpass_mode, eps_uniform, eps, lp_prev, lp, ref, leak, pos_threshold, neg_threshold, leak_dt, fire_scale, fires
):
    """Low-pass, leak and the threshold test over one chunk (views), branch-free so that
    LLVM vectorises it (loops from 0, so no index can be negative)."""
    if lowpass_mode == LOWPASS_OFF:
        for i in range(lp.size):
            _leak_and_test(i, lp[i], ref, leak, leak_dt, pos_threshold, neg_threshold, fire_scale, fires)
    elif lowpass_mode == LOWPASS_UNIFORM:
        for i in range(lp.size):
            lp_new = lp_prev[i] + eps_uniform * (lp[i] - lp_prev[i])
            lp[i] = lp_new
            _leak_and_test(i, lp_new, ref, leak, leak_dt, pos_threshold, neg_threshold, fire_scale, fires)
    else:
        for i in range(lp.size):
            lp_new = lp_prev[i] + eps[i] * (lp[i] - lp_prev[i])
            lp[i] = lp_new
            _leak_and_test(i, lp_new, ref, leak, leak_dt, pos_threshold, neg_threshold, fire_scale, fires)


@njit(cache=True, error_model="numpy", inline="always")
def _zero(a):
    for i in range(a.size):  # from 0 on a view: no negative-index check, vectorised
        a[i] = 0


@njit(cache=True, error_model="numpy")
def crossings_pass(
    lp_prev, lp, ref, lowpass_mode, eps_uniform, eps, leak, leak_dt, pos_threshold, neg_threshold, t_last_us,
    refractory_us, t_prev_us, dt_us, shot_pix, shot_on, counts, accumulate, fires, fire_pix, fire_kept, fire_tau,
    fire_spacing, fire_is_on,
):
    """Advance every pixel by one interval; ref and t_last_us are updated in place.

    lp holds the log response of the new frame on entry and its low-pass (towards it, from
    lp_prev) on return, with gain eps_uniform (float32) or eps (one per pixel) by
    lowpass_mode. All arrays are flat (H·W); `leak` (ln/s) is zeros when leak is off (then
    r − 0·Δt = r exactly), leak_dt the interval in s (float32), `t_last_us` empty when the
    refractory period is off. `fires` is H·W bytes rounded up to whole 8-byte words, zero on
    entry and on return; fire_pix is as long. With `counts` of
    length 2·H·W (ON plane, then OFF), writes every pixel's counts there (adds them to it
    with `accumulate`); the firing pixels are listed in the fire_* buffers either way.
    Shot-noise events (drawn by the caller) come after the crossings: they reset their
    pixel's reference to its new level and are added to `counts`. Returns (number of firing
    pixels, number of crossing events).
    """
    n_px = lp.size
    fire_scale = np.float32(1.0 - COUNT_TOL)
    write_counts = counts.size > 0
    dt_f32 = np.float32(dt_us)
    words = fires.view(np.uint64)
    n_fire = 0
    total = 0
    g_d, g_theta, g_lp_prev = np.empty(_CHUNK, np.float32), np.empty(_CHUNK, np.float32), np.empty(_CHUNK, np.float32)
    g_ref_start, g_since = np.empty(_CHUNK, np.float64), np.empty(_CHUNK, np.int64)
    g_dref, g_last = np.empty(_CHUNK, np.float32), np.empty(_CHUNK, np.int64)
    # Chunks small enough that their slices of the pixel arrays stay in cache between the two
    # loops: first branch-free loops over every pixel of the chunk (LLVM vectorises them) flag
    # the firing pixels, then the crossing arithmetic runs on those few.
    for c0 in range(0, n_px, _CHUNK):
        c1 = min(c0 + _CHUNK, n_px)
        _flag_firing(lowpass_mode, eps_uniform, eps[c0:c1] if lowpass_mode == LOWPASS_PER_PIXEL else eps, lp_prev[c0:c1],
                     lp[c0:c1], ref[c0:c1], leak[c0:c1], pos_threshold[c0:c1], neg_threshold[c0:c1], leak_dt, fire_scale,
                     fires[c0:c1])
        if write_counts and not accumulate:
            _zero(counts[c0:c1])
            _zero(counts[n_px + c0 : n_px + c1])
        # List the chunk's firing pixels, 8 silent ones skipped at once.
        f0 = n_fire
        for w in range(c0 // 8, (c1 + 7) // 8):
            if words[w] == 0:
                continue
            for i in range(8 * w, 8 * w + 8):  # branch-free: always store, advance if firing
                fire_pix[n_fire] = i
                n_fire += fires[i]
            words[w] = 0
        if n_fire == f0:
            continue
        # Gather the firing pixels' values into contiguous scratch (LLVM does not vectorise
        # gathers here), run the arithmetic over it vectorised, then scatter the results.
        pix = fire_pix[f0:n_fire]
        m = pix.size
        d, theta, lpp, ref_start, since = g_d[:m], g_theta[:m], g_lp_prev[:m], g_ref_start[:m], g_since[:m]
        for f in range(m):
            i = pix[f]
            r = ref[i]
            d_i = lp[i] - r
            on_i = d_i > 0
            p_i, q_i = pos_threshold[i], neg_threshold[i]
            d[f] = d_i
            theta[f] = p_i if on_i else -q_i
            lpp[f] = lp_prev[i]
            # D at the interval's start uses the reference before this step's leak.
            ref_start[f] = np.float64(r) + np.float64(leak[i] * leak_dt)
            if refractory_us > 0:
                since[f] = t_last_us[i] - t_prev_us
        kept, tau, spacing, on = fire_kept[f0:n_fire], fire_tau[f0:n_fire], fire_spacing[f0:n_fire], fire_is_on[f0:n_fire]
        dref, last = g_dref[:m], g_last[:m]
        if refractory_us > 0:
            for f in range(m):
                n, tau_first, sp = _crossings(d[f], lpp[f], ref_start[f], theta[f])
                k, tau_first, sp = _refractory(n, tau_first, sp, since[f], refractory_us, dt_us)
                kept[f], tau[f], spacing[f], on[f] = k, np.float32(tau_first), np.float32(sp), d[f] > 0
                dref[f] = np.float32(np.float64(n) * np.float64(theta[f]))
                last[f] = _offset_us(np.float32(tau_first), np.float32(sp), max(k - 1, 0), dt_f32)
        else:
            for f in range(m):
                n, tau_first, sp = _crossings(d[f], lpp[f], ref_start[f], theta[f])
                kept[f], tau[f], spacing[f], on[f] = n, np.float32(tau_first), np.float32(sp), d[f] > 0
                dref[f] = np.float32(np.float64(n) * np.float64(theta[f]))
        for f in range(m):
            i = pix[f]
            # The reference advances by every crossing, dropped ones included (drop semantics).
            ref[i] = ref[i] + dref[f]
            if refractory_us > 0:
                t_last_us[i] = t_prev_us + last[f] if kept[f] > 0 else t_last_us[i]
            total += kept[f]
            if write_counts:
                counts[i if on[f] else n_px + i] += kept[f]
    for s in range(shot_pix.size):
        i = shot_pix[s]
        ref[i] = lp[i]
        if write_counts:
            counts[i if shot_on[s] else n_px + i] += 1
    return n_fire, total


@njit(cache=True, error_model="numpy")
def emit_sorted(
    n_fire, fire_pix, fire_kept, fire_tau, fire_spacing, fire_is_on, shot_pix, shot_offset, shot_on, width, t_prev_us, dt_us,
    out_x, out_y, out_t, out_p,
):
    """Write the crossings, then the shot-noise events, into the output fields sorted by t.

    A counting sort on the µs offset, stable: equal times keep the order crossings (pixel by
    pixel, in rank order), then shot noise, which is the order a stable argsort of the
    concatenated lists gives.
    """
    dt_f32 = np.float32(dt_us)
    start = np.zeros(dt_us + 2, np.int64)
    for f in range(n_fire):
        for r in range(fire_kept[f]):
            start[_offset_us(fire_tau[f], fire_spacing[f], r, dt_f32) + 1] += 1
    for s in range(shot_offset.size):
        start[shot_offset[s] + 1] += 1
    for o in range(1, dt_us + 2):
        start[o] += start[o - 1]
    for f in range(n_fire):
        y, x = divmod(fire_pix[f], width)
        for r in range(fire_kept[f]):
            o = _offset_us(fire_tau[f], fire_spacing[f], r, dt_f32)
            k = start[o]
            start[o] = k + 1
            out_x[k] = x
            out_y[k] = y
            out_t[k] = t_prev_us + o
            out_p[k] = fire_is_on[f]
    for s in range(shot_offset.size):
        o = shot_offset[s]
        k = start[o]
        start[o] = k + 1
        y, x = divmod(shot_pix[s], width)
        out_x[k] = x
        out_y[k] = y
        out_t[k] = t_prev_us + o
        out_p[k] = shot_on[s]


@njit(cache=True, error_model="numpy")
def emit_unsorted(n_fire, fire_pix, fire_kept, fire_tau, fire_spacing, fire_is_on, dt_us, out_pix, out_offset, out_on):
    """The crossings as flat lists (pixel by pixel, rank order), for intervals too long to
    counting-sort; the caller sorts them."""
    dt_f32 = np.float32(dt_us)
    k = 0
    for f in range(n_fire):
        for r in range(fire_kept[f]):
            out_pix[k] = fire_pix[f]
            out_offset[k] = _offset_us(fire_tau[f], fire_spacing[f], r, dt_f32)
            out_on[k] = fire_is_on[f]
            k += 1


@njit(cache=True, error_model="numpy")
def frame_bounds(bits):
    """(valid, bits of the minimum) of a float32 frame given as its int32 bit patterns.

    Valid means every value is >= 0 (−0.0 included) and finite, not NaN. Non-negative floats
    order like their bit patterns and every negative one has the sign bit set, so integer
    min/max decide it in one vectorised pass.
    """
    lo = np.int32(0x7FFFFFFF)
    hi = np.int32(0)
    for i in range(bits.size):
        b = bits[i]
        b = np.int32(0) if b == np.int32(-0x80000000) else b  # −0.0 counts as 0
        lo = b if b < lo else lo
        hi = b if b > hi else hi
    return lo >= 0 and hi < np.int32(0x7F800000), lo


@njit(cache=True, error_model="numpy")
def accept_shot_noise(pix, u, frame, full_level):
    """The drawn pixels kept by thinning: u < 1 − 0.75·min(1, I/full_level), in numpy's
    precisions (float32 rate, compared as float64)."""
    keep = np.empty(pix.size, np.bool_)
    m = 0
    for s in range(pix.size):
        b = frame[pix[s]] / full_level
        b = b if b < np.float32(1.0) else np.float32(1.0)
        keep[s] = u[s] < np.float64(np.float32(1.0) - np.float32(0.75) * b)
        m += keep[s]
    out = np.empty(m, np.int64)
    k = 0
    for s in range(pix.size):
        if keep[s]:
            out[k] = pix[s]
            k += 1
    return out
