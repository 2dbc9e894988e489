//! The servo's hot kernel for the locally connected model: one (channel, level) of
//! `servo_terms`, specialised for the common shapes (n_f in {3, 5}, widths a multiple of 8, maps
//! up to 36x36 once padded) and compiled twice: once for the baseline target, once with AVX2 + FMA
//! selected at run time. Everything else falls back to the generic kernel in
//! [`crate::bilinear`].
//!
//! Why it is fast: the weights are laid out `[row][t][dy][dx][x]`, so for one output row and
//! one term the loop reads n_f^2 contiguous runs of N weights and multiplies them with N
//! shifted inputs from a zero-padded copy of the map (no bounds logic in the inner loop); a
//! fixed N (32, 16 or 8) lets the compiler keep the N accumulators in vector registers. The
//! products that make zz, jz and jj are accumulated lane-wise in f32 (vectorised) and summed
//! in f64 once per (channel, level), so every weight is touched exactly once per step.

use crate::bilinear::{LevelGeom, Variant, N_TERMS};
use crate::servo::{sym4_index, ChannelTerms};

/// Largest padded map (H + n_f - 1) * (W + n_f - 1) the fast kernel handles (36 x 36 and a margin).
const MAX_PAD: usize = 1600;

/// The fast kernel, or None when the shape is not one it specialises.
#[inline]
pub(crate) fn lc_terms(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    ys: &[f32],
) -> Option<ChannelTerms> {
    if g.variant != Variant::LocallyConnected || !(g.nf == 3 || g.nf == 5) {
        return None;
    }
    if (g.h + g.nf - 1) * (g.w + g.nf - 1) > MAX_PAD || g.w % 8 != 0 {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            return Some(unsafe { lc_terms_avx2(g, w, b, y, ys) });
        }
    }
    Some(dispatch::<false>(g, w, b, y, ys))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn lc_terms_avx2(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    ys: &[f32],
) -> ChannelTerms {
    dispatch::<true>(g, w, b, y, ys)
}

#[inline(always)]
fn dispatch<const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    ys: &[f32],
) -> ChannelTerms {
    match (g.nf, g.w % 32 == 0, g.w % 16 == 0) {
        (5, true, _) => kernel::<5, 32, FMA>(g, w, b, y, ys),
        (5, false, true) => kernel::<5, 16, FMA>(g, w, b, y, ys),
        (5, false, false) => kernel::<5, 8, FMA>(g, w, b, y, ys),
        (_, true, _) => kernel::<3, 32, FMA>(g, w, b, y, ys),
        (_, false, true) => kernel::<3, 16, FMA>(g, w, b, y, ys),
        (_, false, false) => kernel::<3, 8, FMA>(g, w, b, y, ys),
    }
}

#[inline(always)]
fn madd<const FMA: bool>(acc: f32, a: f32, b: f32) -> f32 {
    if FMA {
        a.mul_add(b, acc)
    } else {
        acc + a * b
    }
}

/// How far ahead (in f32) of the read position weights are prefetched. The weights of a deep
/// model (hundreds of MB) come from DRAM; hardware prefetchers alone leave the single stream
/// short of the machine's bandwidth while the core is busy multiplying.
const PREFETCH_AHEAD: usize = 8192;

/// Hint the cache to fetch the weights `PREFETCH_AHEAD` floats past `w[o]` (two cache lines).
#[inline(always)]
fn prefetch(w: &[f32], o: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // wrapping_add: the address may lie past the slice; a prefetch never faults and reads
        // nothing the program can observe.
        let p = w.as_ptr().wrapping_add(o + PREFETCH_AHEAD) as *const i8;
        // SAFETY: prefetch is a hint with no memory-safety requirements on the address.
        unsafe {
            _mm_prefetch::<_MM_HINT_T0>(p);
            _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(64));
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (w, o);
}

/// Number of lane accumulators: zz, jz[4], jj[10].
const N_ACC: usize = 15;

#[inline(always)]
fn kernel<const NF: usize, const N: usize, const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y_star: &[f32],
) -> ChannelTerms {
    let (h, wd) = (g.h, g.w);
    let pw = wd + NF - 1;
    let r = NF / 2;
    let row_w = N_TERMS * NF * NF * wd;
    assert!(
        w.len() == h * row_w
            && b.len() == h * N_TERMS * wd
            && y.len() == h * wd
            && y_star.len() == h * wd
    );
    assert!((h + NF - 1) * pw <= MAX_PAD && wd % N == 0);

    let mut pad = [0.0f32; MAX_PAD];
    for row in 0..h {
        pad[(row + r) * pw + r..(row + r) * pw + r + wd]
            .copy_from_slice(&y[row * wd..(row + 1) * wd]);
    }
    let mut lanes = [[0.0f32; N]; N_ACC];
    for row in 0..h {
        let wr = &w[row * row_w..(row + 1) * row_w];
        let br = &b[row * N_TERMS * wd..(row + 1) * N_TERMS * wd];
        for x0 in (0..wd).step_by(N) {
            let mut a = [[0.0f32; N]; N_TERMS];
            for (t, at) in a.iter_mut().enumerate() {
                let mut acc: [f32; N] = br[t * wd + x0..t * wd + x0 + N].try_into().unwrap();
                for dy in 0..NF {
                    let prow = &pad[(row + dy) * pw + x0..(row + dy) * pw + x0 + N + NF - 1];
                    for dx in 0..NF {
                        let o = ((t * NF + dy) * NF + dx) * wd + x0;
                        prefetch(wr, o);
                        let ws: &[f32; N] = wr[o..o + N].try_into().unwrap();
                        let yv: &[f32; N] = prow[dx..dx + N].try_into().unwrap();
                        for i in 0..N {
                            acc[i] = madd::<FMA>(acc[i], ws[i], yv[i]);
                        }
                    }
                }
                *at = acc;
            }
            let yr: &[f32; N] = y[row * wd + x0..row * wd + x0 + N].try_into().unwrap();
            let sr: &[f32; N] = y_star[row * wd + x0..row * wd + x0 + N].try_into().unwrap();
            for i in 0..N {
                let z = sr[i] - (yr[i] + a[0][i]);
                let j = [a[1][i], a[2][i], a[3][i], a[4][i]];
                lanes[0][i] = madd::<FMA>(lanes[0][i], z, z);
                for k in 0..4 {
                    lanes[1 + k][i] = madd::<FMA>(lanes[1 + k][i], j[k], z);
                }
                let mut m = 5;
                for p in 0..4 {
                    for q in p..4 {
                        lanes[m][i] = madd::<FMA>(lanes[m][i], j[p], j[q]);
                        m += 1;
                    }
                }
            }
        }
    }
    let inv = 1.0 / (h * wd) as f64;
    let sum = |l: &[f32; N]| l.iter().map(|&v| v as f64).sum::<f64>() * inv;
    let mut t = ChannelTerms {
        zz: sum(&lanes[0]),
        ..Default::default()
    };
    for k in 0..4 {
        t.jz[k] = sum(&lanes[1 + k]);
    }
    let mut m = 5;
    for p in 0..4 {
        for q in p..4 {
            t.jj[sym4_index(p, q)] = sum(&lanes[m]);
            m += 1;
        }
    }
    t
}

/// One training sample of one locally connected (channel, level), fast path: forward pass,
/// residual r = yhat' - y', loss gradient with respect to the term maps (`gt`, bias layout,
/// scaled by `scale` = 1 / batch) and its backward pass into `gw` and `gb`. Returns sum r^2,
/// or None when the shape is not one the fast kernels specialise (the caller falls back).
#[allow(clippy::too_many_arguments)]
#[inline]
#[cfg(feature = "train")]
pub(crate) fn lc_train_sample(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y1: &[f32],
    u: &[f32; 4],
    scale: f32,
    gt: &mut [f32],
    gw: &mut [f32],
    gb: &mut [f32],
) -> Option<f64> {
    if g.variant != Variant::LocallyConnected || !(g.nf == 3 || g.nf == 5) {
        return None;
    }
    if (g.h + g.nf - 1) * (g.w + g.nf - 1) > MAX_PAD || g.w % 8 != 0 {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            return Some(unsafe { train_avx2(g, w, b, y, y1, u, scale, gt, gw, gb) });
        }
    }
    Some(train_dispatch::<false>(
        g, w, b, y, y1, u, scale, gt, gw, gb,
    ))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
unsafe fn train_avx2(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y1: &[f32],
    u: &[f32; 4],
    scale: f32,
    gt: &mut [f32],
    gw: &mut [f32],
    gb: &mut [f32],
) -> f64 {
    train_dispatch::<true>(g, w, b, y, y1, u, scale, gt, gw, gb)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
fn train_dispatch<const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y1: &[f32],
    u: &[f32; 4],
    scale: f32,
    gt: &mut [f32],
    gw: &mut [f32],
    gb: &mut [f32],
) -> f64 {
    match (g.nf, g.w % 32 == 0, g.w % 16 == 0) {
        (5, true, _) => train_kernel::<5, 32, FMA>(g, w, b, y, y1, u, scale, gt, gw, gb),
        (5, false, true) => train_kernel::<5, 16, FMA>(g, w, b, y, y1, u, scale, gt, gw, gb),
        (5, false, false) => train_kernel::<5, 8, FMA>(g, w, b, y, y1, u, scale, gt, gw, gb),
        (_, true, _) => train_kernel::<3, 32, FMA>(g, w, b, y, y1, u, scale, gt, gw, gb),
        (_, false, true) => train_kernel::<3, 16, FMA>(g, w, b, y, y1, u, scale, gt, gw, gb),
        (_, false, false) => train_kernel::<3, 8, FMA>(g, w, b, y, y1, u, scale, gt, gw, gb),
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
fn train_kernel<const NF: usize, const N: usize, const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    y1: &[f32],
    u: &[f32; 4],
    scale: f32,
    gt: &mut [f32],
    gw: &mut [f32],
    gb: &mut [f32],
) -> f64 {
    let (h, wd) = (g.h, g.w);
    let pw = wd + NF - 1;
    let r = NF / 2;
    let row_w = N_TERMS * NF * NF * wd;
    let nb = h * N_TERMS * wd;
    assert!(
        w.len() == h * row_w
            && gw.len() == w.len()
            && b.len() == nb
            && gb.len() == nb
            && gt.len() == nb
    );
    assert!(y.len() == h * wd && y1.len() == h * wd && (h + NF - 1) * pw <= MAX_PAD && wd % N == 0);
    let ut = [1.0f32, u[0], u[1], u[2], u[3]];

    let mut pad = [0.0f32; MAX_PAD];
    for row in 0..h {
        pad[(row + r) * pw + r..(row + r) * pw + r + wd]
            .copy_from_slice(&y[row * wd..(row + 1) * wd]);
    }
    let mut loss = 0.0f64;
    for row in 0..h {
        train_row::<NF, N, FMA>(
            wd,
            row,
            &pad[..(h + NF - 1) * pw],
            y,
            y1,
            &ut,
            scale,
            &w[row * row_w..(row + 1) * row_w],
            &b[row * N_TERMS * wd..(row + 1) * N_TERMS * wd],
            &mut gw[row * row_w..(row + 1) * row_w],
            &mut gb[row * N_TERMS * wd..(row + 1) * N_TERMS * wd],
            &mut gt[row * N_TERMS * wd..(row + 1) * N_TERMS * wd],
            &mut loss,
        );
    }
    loss
}

/// One output row of one sample: forward, residual, backward (the body of the training
/// kernels, shared so that the per-sample and the batched kernel compute bitwise alike).
/// `gt` (bias layout, this row) receives d loss / d a_t unless it is empty.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
fn train_row<const NF: usize, const N: usize, const FMA: bool>(
    wd: usize,
    row: usize,
    pad: &[f32],
    y: &[f32],
    y1: &[f32],
    ut: &[f32; N_TERMS],
    scale: f32,
    wr: &[f32],
    br: &[f32],
    gwr: &mut [f32],
    gbr: &mut [f32],
    gt: &mut [f32],
    loss: &mut f64,
) {
    let pw = wd + NF - 1;
    for x0 in (0..wd).step_by(N) {
        // Forward: term maps of this chunk.
        let mut a = [[0.0f32; N]; N_TERMS];
        for (t, at) in a.iter_mut().enumerate() {
            let mut acc: [f32; N] = br[t * wd + x0..t * wd + x0 + N].try_into().unwrap();
            for dy in 0..NF {
                let prow = &pad[(row + dy) * pw + x0..(row + dy) * pw + x0 + N + NF - 1];
                for dx in 0..NF {
                    let o = ((t * NF + dy) * NF + dx) * wd + x0;
                    let ws: &[f32; N] = wr[o..o + N].try_into().unwrap();
                    let yv: &[f32; N] = prow[dx..dx + N].try_into().unwrap();
                    for i in 0..N {
                        acc[i] = madd::<FMA>(acc[i], ws[i], yv[i]);
                    }
                }
            }
            *at = acc;
        }
        // Residual and d loss / d a_t = r u_t / batch.
        let yr: &[f32; N] = y[row * wd + x0..row * wd + x0 + N].try_into().unwrap();
        let y1r: &[f32; N] = y1[row * wd + x0..row * wd + x0 + N].try_into().unwrap();
        let mut rs = [0.0f32; N];
        let mut l2 = [0.0f32; N];
        for i in 0..N {
            let mut pred = yr[i] + a[0][i];
            for j in 0..4 {
                pred = madd::<FMA>(pred, ut[j + 1], a[j + 1][i]);
            }
            let res = pred - y1r[i];
            l2[i] = res * res;
            rs[i] = res * scale;
        }
        *loss += l2.iter().map(|&v| v as f64).sum::<f64>();
        // Backward: the same weights in the same order, now accumulating gradients.
        for t in 0..N_TERMS {
            let gtr: [f32; N] = std::array::from_fn(|i| rs[i] * ut[t]);
            let bo = t * wd + x0;
            if !gt.is_empty() {
                gt[bo..bo + N].copy_from_slice(&gtr);
            }
            for i in 0..N {
                gbr[bo + i] += gtr[i];
            }
            for dy in 0..NF {
                let prow = &pad[(row + dy) * pw + x0..(row + dy) * pw + x0 + N + NF - 1];
                for dx in 0..NF {
                    let o = ((t * NF + dy) * NF + dx) * wd + x0;
                    let gs: &mut [f32; N] = (&mut gwr[o..o + N]).try_into().unwrap();
                    let yv: &[f32; N] = prow[dx..dx + N].try_into().unwrap();
                    fma_lanes::<N, FMA>(gs, &gtr, yv);
                }
            }
        }
    }
}

/// `acc[i] = madd(acc[i], a[i], b[i])` for every lane. With FMA on x86_64 this is explicit
/// AVX2 (`vfmadd` on 8 lanes, the same fused rounding as `f32::mul_add`, so bitwise equal):
/// LLVM's SLP vectorizer leaves this loop scalar when the kernel around it grows (measured
/// in the batched kernel), so it is not left to chance.
#[inline(always)]
#[cfg(feature = "train")]
fn fma_lanes<const N: usize, const FMA: bool>(acc: &mut [f32; N], a: &[f32; N], b: &[f32; N]) {
    #[cfg(target_arch = "x86_64")]
    if FMA && N % 8 == 0 {
        use std::arch::x86_64::{_mm256_fmadd_ps, _mm256_loadu_ps, _mm256_storeu_ps};
        for k in (0..N).step_by(8) {
            // SAFETY: FMA = true is only instantiated inside `#[target_feature(enable =
            // "avx2,fma")]` functions called after runtime detection; k + 8 <= N.
            unsafe {
                let r = _mm256_fmadd_ps(
                    _mm256_loadu_ps(a.as_ptr().add(k)),
                    _mm256_loadu_ps(b.as_ptr().add(k)),
                    _mm256_loadu_ps(acc.as_ptr().add(k)),
                );
                _mm256_storeu_ps(acc.as_mut_ptr().add(k), r);
            }
        }
        return;
    }
    for i in 0..N {
        acc[i] = madd::<FMA>(acc[i], a[i], b[i]);
    }
}

/// A whole mini-batch of one locally connected (channel, level), fast path: for each output
/// row, every sample's forward pass, residual and backward pass in turn, so that the row's
/// weights and gradients (16 KB each for a 32-wide map, n_f = 5) stay in L1 across the batch
/// instead of streaming through the cache once per sample. Every sum is taken in the order
/// of [`lc_train_sample`] called sample after sample (gradients accumulate over samples in
/// batch order, each sample's loss over (row, chunk) in order, then the samples' losses in
/// batch order), so the result is bitwise that of the per-sample loop.
/// `pads` and `losses` are scratch. Returns sum r^2, or None for shapes without a fast kernel.
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
pub(crate) fn lc_train_batch(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    ys: &[&[f32]],
    y1s: &[&[f32]],
    us: &[[f32; 4]],
    scale: f32,
    gw: &mut [f32],
    gb: &mut [f32],
    pads: &mut Vec<f32>,
    losses: &mut Vec<f64>,
) -> Option<f64> {
    if g.variant != Variant::LocallyConnected || !(g.nf == 3 || g.nf == 5) {
        return None;
    }
    if (g.h + g.nf - 1) * (g.w + g.nf - 1) > MAX_PAD || g.w % 8 != 0 {
        return None;
    }
    assert!(ys.len() == y1s.len() && ys.len() == us.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU supports the features the function is compiled for.
            return Some(unsafe { batch_avx2(g, w, b, ys, y1s, us, scale, gw, gb, pads, losses) });
        }
    }
    Some(batch_dispatch::<false>(
        g, w, b, ys, y1s, us, scale, gw, gb, pads, losses,
    ))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
unsafe fn batch_avx2(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    ys: &[&[f32]],
    y1s: &[&[f32]],
    us: &[[f32; 4]],
    scale: f32,
    gw: &mut [f32],
    gb: &mut [f32],
    pads: &mut Vec<f32>,
    losses: &mut Vec<f64>,
) -> f64 {
    batch_dispatch::<true>(g, w, b, ys, y1s, us, scale, gw, gb, pads, losses)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
fn batch_dispatch<const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    ys: &[&[f32]],
    y1s: &[&[f32]],
    us: &[[f32; 4]],
    scale: f32,
    gw: &mut [f32],
    gb: &mut [f32],
    pads: &mut Vec<f32>,
    losses: &mut Vec<f64>,
) -> f64 {
    macro_rules! go {
        ($nf:literal, $n:literal) => {
            batch_kernel::<$nf, $n, FMA>(g, w, b, ys, y1s, us, scale, gw, gb, pads, losses)
        };
    }
    match (g.nf, g.w % 32 == 0, g.w % 16 == 0) {
        (5, true, _) => go!(5, 32),
        (5, false, true) => go!(5, 16),
        (5, false, false) => go!(5, 8),
        (_, true, _) => go!(3, 32),
        (_, false, true) => go!(3, 16),
        (_, false, false) => go!(3, 8),
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
fn batch_kernel<const NF: usize, const N: usize, const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    ys: &[&[f32]],
    y1s: &[&[f32]],
    us: &[[f32; 4]],
    scale: f32,
    gw: &mut [f32],
    gb: &mut [f32],
    pads: &mut Vec<f32>,
    losses: &mut Vec<f64>,
) -> f64 {
    let (h, wd) = (g.h, g.w);
    let pw = wd + NF - 1;
    let plane = (h + NF - 1) * pw;
    let r = NF / 2;
    let row_w = N_TERMS * NF * NF * wd;
    let nb = h * N_TERMS * wd;
    let bs = ys.len();
    assert!(w.len() == h * row_w && gw.len() == w.len() && b.len() == nb && gb.len() == nb);
    assert!(plane <= MAX_PAD && wd % N == 0);
    assert!(ys.iter().chain(y1s).all(|y| y.len() == h * wd));
    pads.clear();
    pads.resize(bs * plane, 0.0);
    for (pad, y) in pads.chunks_exact_mut(plane).zip(ys) {
        for row in 0..h {
            pad[(row + r) * pw + r..(row + r) * pw + r + wd]
                .copy_from_slice(&y[row * wd..(row + 1) * wd]);
        }
    }
    losses.clear();
    losses.resize(bs, 0.0);
    for row in 0..h {
        let wr = &w[row * row_w..(row + 1) * row_w];
        let br = &b[row * N_TERMS * wd..(row + 1) * N_TERMS * wd];
        let gwr = &mut gw[row * row_w..(row + 1) * row_w];
        let gbr = &mut gb[row * N_TERMS * wd..(row + 1) * N_TERMS * wd];
        for s in 0..bs {
            let u = &us[s];
            let ut = [1.0f32, u[0], u[1], u[2], u[3]];
            train_row::<NF, N, FMA>(
                wd,
                row,
                &pads[s * plane..(s + 1) * plane],
                ys[s],
                y1s[s],
                &ut,
                scale,
                wr,
                br,
                gwr,
                gbr,
                &mut [],
                &mut losses[s],
            );
        }
    }
    losses.iter().fold(0.0, |acc, &l| acc + l)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bilinear::channel_terms_generic;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn fast_kernels_match_the_generic_kernel() {
        let mut rng = ChaCha8Rng::seed_from_u64(80);
        let mut fast_shapes = 0;
        for &(h, wd, nf) in &[
            (32, 32, 5),
            (16, 16, 5),
            (8, 8, 5),
            (6, 24, 5),
            (4, 64, 3),
            (32, 32, 3),
            (5, 8, 3),
            (9, 12, 5),
            (8, 8, 7),
        ] {
            let g = LevelGeom {
                h,
                w: wd,
                nf,
                variant: Variant::LocallyConnected,
            };
            let w: Vec<f32> = (0..g.w_len())
                .map(|_| rng.random_range(-0.3..0.3))
                .collect();
            let b: Vec<f32> = (0..g.b_len())
                .map(|_| rng.random_range(-0.3..0.3))
                .collect();
            let y: Vec<f32> = (0..h * wd).map(|_| rng.random_range(-2.0..2.0)).collect();
            let ys: Vec<f32> = (0..h * wd).map(|_| rng.random_range(-2.0..2.0)).collect();
            let want = channel_terms_generic(&g, &w, &b, &y, &ys);
            let close = |a: f64, b: f64| (a - b).abs() <= 2e-5 * (1.0 + b.abs());
            let check = |got: &ChannelTerms, what: &str| {
                assert!(
                    close(got.zz, want.zz),
                    "{what} {h}x{wd} nf{nf}: zz {} vs {}",
                    got.zz,
                    want.zz
                );
                assert!(
                    got.jz.iter().zip(&want.jz).all(|(a, b)| close(*a, *b)),
                    "{what} jz"
                );
                assert!(
                    got.jj.iter().zip(&want.jj).all(|(a, b)| close(*a, *b)),
                    "{what} jj"
                );
            };
            match lc_terms(&g, &w, &b, &y, &ys) {
                Some(got) => {
                    fast_shapes += 1;
                    check(&got, "runtime-selected");
                    check(&dispatch::<false>(&g, &w, &b, &y, &ys), "baseline");
                }
                None => assert!(
                    wd % 8 != 0 || !(nf == 3 || nf == 5),
                    "{h}x{wd} nf{nf} should be fast"
                ),
            }
        }
        assert_eq!(fast_shapes, 7);
    }

    #[cfg(feature = "train")]
    #[test]
    fn fast_training_sample_matches_the_generic_passes() {
        use crate::bilinear::{backward, forward};
        let mut rng = ChaCha8Rng::seed_from_u64(81);
        for &(h, wd, nf) in &[(32, 32, 5), (16, 16, 5), (8, 8, 5), (6, 24, 3)] {
            let g = LevelGeom {
                h,
                w: wd,
                nf,
                variant: Variant::LocallyConnected,
            };
            let w: Vec<f32> = (0..g.w_len())
                .map(|_| rng.random_range(-0.3..0.3))
                .collect();
            let b: Vec<f32> = (0..g.b_len())
                .map(|_| rng.random_range(-0.3..0.3))
                .collect();
            let y: Vec<f32> = (0..h * wd).map(|_| rng.random_range(-2.0..2.0)).collect();
            let y1: Vec<f32> = (0..h * wd).map(|_| rng.random_range(-2.0..2.0)).collect();
            let u = [0.3f32, -0.8, 0.5, 0.1];
            let scale = 0.25;
            // Generic: forward, residual, backward (starting from nonzero gradients).
            let init_w: Vec<f32> = (0..g.w_len())
                .map(|_| rng.random_range(-0.1..0.1))
                .collect();
            let init_b: Vec<f32> = (0..g.b_len())
                .map(|_| rng.random_range(-0.1..0.1))
                .collect();
            let (mut gt0, mut gw0, mut gb0) =
                (vec![0.0f32; g.b_len()], init_w.clone(), init_b.clone());
            let mut loss0 = 0.0f64;
            forward(&g, &w, &b, &y, |p, a| {
                let r = y[p] + a[0] + u[0] * a[1] + u[1] * a[2] + u[2] * a[3] + u[3] * a[4] - y1[p];
                loss0 += (r as f64).powi(2);
                gt0[g.b_index(0, p)] = r * scale;
                for j in 0..4 {
                    gt0[g.b_index(j + 1, p)] = r * scale * u[j];
                }
            });
            backward(&g, &gt0, &y, &mut gw0, &mut gb0);
            let (mut gt1, mut gw1, mut gb1) = (vec![0.0f32; g.b_len()], init_w, init_b);
            let loss1 =
                lc_train_sample(&g, &w, &b, &y, &y1, &u, scale, &mut gt1, &mut gw1, &mut gb1)
                    .unwrap();
            assert!(
                (loss0 - loss1).abs() < 1e-4 * loss0,
                "{h}x{wd}: loss {loss0} vs {loss1}"
            );
            let close = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs()))
            };
            assert!(
                close(&gt1, &gt0) && close(&gb1, &gb0) && close(&gw1, &gw0),
                "{h}x{wd} nf{nf}: gradients differ"
            );
        }
    }

    #[cfg(feature = "train")]
    #[test]
    fn batched_training_kernel_equals_the_per_sample_loop_bitwise() {
        let mut rng = ChaCha8Rng::seed_from_u64(82);
        for &(h, wd, nf) in &[(32, 32, 5), (16, 16, 5), (8, 8, 5), (6, 24, 3)] {
            let g = LevelGeom {
                h,
                w: wd,
                nf,
                variant: Variant::LocallyConnected,
            };
            let w: Vec<f32> = (0..g.w_len())
                .map(|_| rng.random_range(-0.3..0.3))
                .collect();
            let b: Vec<f32> = (0..g.b_len())
                .map(|_| rng.random_range(-0.3..0.3))
                .collect();
            let bs = 5;
            let ys: Vec<Vec<f32>> = (0..bs)
                .map(|_| (0..h * wd).map(|_| rng.random_range(-2.0..2.0)).collect())
                .collect();
            let y1s: Vec<Vec<f32>> = (0..bs)
                .map(|_| (0..h * wd).map(|_| rng.random_range(-2.0..2.0)).collect())
                .collect();
            let us: Vec<[f32; 4]> = (0..bs)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let (mut gw0, mut gb0, mut gt) = (
                vec![0.0; g.w_len()],
                vec![0.0; g.b_len()],
                vec![0.0; g.b_len()],
            );
            let mut loss0 = 0.0f64;
            for s in 0..bs {
                loss0 += lc_train_sample(
                    &g, &w, &b, &ys[s], &y1s[s], &us[s], 0.2, &mut gt, &mut gw0, &mut gb0,
                )
                .unwrap();
            }
            let (mut gw1, mut gb1) = (vec![0.0; g.w_len()], vec![0.0; g.b_len()]);
            let yr: Vec<&[f32]> = ys.iter().map(|v| v.as_slice()).collect();
            let y1r: Vec<&[f32]> = y1s.iter().map(|v| v.as_slice()).collect();
            let loss1 = lc_train_batch(
                &g,
                &w,
                &b,
                &yr,
                &y1r,
                &us,
                0.2,
                &mut gw1,
                &mut gb1,
                &mut Vec::new(),
                &mut Vec::new(),
            )
            .unwrap();
            assert_eq!(loss0.to_bits(), loss1.to_bits(), "{h}x{wd}");
            assert!(
                gw0.iter()
                    .zip(&gw1)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{h}x{wd} gw"
            );
            assert!(
                gb0.iter()
                    .zip(&gb1)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{h}x{wd} gb"
            );
        }
    }
}
