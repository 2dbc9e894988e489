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

/// The fast kernel, or None when the shape is not one it specialises. With `maps` (length
/// N_TERMS * h * w, layout `[t][p]`) it also keeps the term maps a_t(p) it computed: the
/// prediction f(y, u) = y + a_0 + sum_j u_j a_(j+1) of any action (the servo's feedforward).
#[inline]
pub(crate) fn lc_terms(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    ys: &[f32],
    sw: Option<&[f32]>,
    maps: Option<&mut [f32]>,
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
            return Some(unsafe { lc_terms_avx2(g, w, b, y, ys, sw, maps) });
        }
    }
    Some(dispatch::<false>(g, w, b, y, ys, sw, maps))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn lc_terms_avx2(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    ys: &[f32],
    sw: Option<&[f32]>,
    maps: Option<&mut [f32]>,
) -> ChannelTerms {
    dispatch::<true>(g, w, b, y, ys, sw, maps)
}

#[inline(always)]
fn dispatch<const FMA: bool>(
    g: &LevelGeom,
    w: &[f32],
    b: &[f32],
    y: &[f32],
    ys: &[f32],
    sw: Option<&[f32]>,
    maps: Option<&mut [f32]>,
) -> ChannelTerms {
    match (g.nf, g.w % 32 == 0, g.w % 16 == 0) {
        (5, true, _) => kernel::<5, 32, FMA>(g, w, b, y, ys, sw, maps),
        (5, false, true) => kernel::<5, 16, FMA>(g, w, b, y, ys, sw, maps),
        (5, false, false) => kernel::<5, 8, FMA>(g, w, b, y, ys, sw, maps),
        (_, true, _) => kernel::<3, 32, FMA>(g, w, b, y, ys, sw, maps),
        (_, false, true) => kernel::<3, 16, FMA>(g, w, b, y, ys, sw, maps),
        (_, false, false) => kernel::<3, 8, FMA>(g, w, b, y, ys, sw, maps),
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
    sw: Option<&[f32]>,
    mut maps: Option<&mut [f32]>,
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
            && sw.is_none_or(|s| s.len() == h * wd)
            && maps.as_ref().is_none_or(|m| m.len() == N_TERMS * h * wd)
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
            if let Some(m) = maps.as_deref_mut() {
                for (t, at) in a.iter().enumerate() {
                    let o = t * h * wd + row * wd + x0;
                    m[o..o + N].copy_from_slice(at);
                }
            }
            let yr: &[f32; N] = y[row * wd + x0..row * wd + x0 + N].try_into().unwrap();
            let sr: &[f32; N] = y_star[row * wd + x0..row * wd + x0 + N].try_into().unwrap();
            let wr: Option<&[f32; N]> =
                sw.map(|s| s[row * wd + x0..row * wd + x0 + N].try_into().unwrap());
            for i in 0..N {
                let mut z = sr[i] - (yr[i] + a[0][i]);
                let mut j = [a[1][i], a[2][i], a[3][i], a[4][i]];
                if let Some(wr) = wr {
                    z *= wr[i];
                    j = j.map(|v| v * wr[i]);
                }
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
/// or None when the shape is not one the fast kernels specialise. The per-sample reference
/// the batched kernels are tested against (training runs the batched ones).
#[allow(clippy::too_many_arguments)]
#[inline]
#[cfg(all(feature = "train", test))]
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
#[cfg(all(feature = "train", test))]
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
#[cfg(all(feature = "train", test))]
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
#[cfg(all(feature = "train", test))]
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
/// row, every sample's forward pass, residual and backward pass, so that the row's weights and
/// gradients (16 KB each for a 32-wide map, n_f = 5) stay in L1 across the batch instead of
/// streaming through the cache once per sample (with AVX2 + FMA the register-blocked kernel
/// of [`blocked`], which adds each gradient vector over the batch in registers and stores it
/// once; otherwise [`train_row`] sample after sample). Every sum is taken in the order
/// of [`lc_train_sample`] called sample after sample (gradients accumulate over samples in
/// batch order, each sample's loss over (row, chunk) in order, then the samples' losses in
/// batch order), so the result is bitwise that of the per-sample loop.
/// Shapes without that kernel (widths that are not a multiple of 8: the 4x4, 2x2 and 1x1
/// levels of the native-resolution deep features) take [`narrow::train_batch`], which puts
/// the batch on the vector lanes instead of the columns (not bitwise the per-sample loop:
/// its sums run over the batch first).
/// `scratch` is reused across calls. Returns sum r^2, or None for the fully connected variant.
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
    scratch: &mut TrainScratch,
) -> Option<f64> {
    if !has_fast_training_kernel(g) {
        return (g.variant == Variant::LocallyConnected).then(|| {
            narrow::train_batch(g, w, b, ys, y1s, us, scale, gw, gb, &mut scratch.narrow)
        });
    }
    assert!(ys.len() == y1s.len() && ys.len() == us.len());
    assert!(w.len() == g.w_len() && gw.len() == w.len());
    assert!(b.len() == g.b_len() && gb.len() == b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if avx2_fma() {
            let out = blocked::Out {
                w: w.as_ptr() as *mut f32,
                b: b.as_ptr() as *mut f32,
                gw: gw.as_mut_ptr(),
                gb: gb.as_mut_ptr(),
                m: std::ptr::null_mut(),
                v: std::ptr::null_mut(),
                mb: std::ptr::null_mut(),
                vb: std::ptr::null_mut(),
                step: AdamStep::default(),
            };
            // SAFETY: the CPU supports the kernel's features; the slices have the lengths the
            // kernel indexes (checked above) and, without ADAM, w and b are only read.
            return Some(unsafe {
                blocked::dispatch::<false>(g, &out, ys, y1s, us, scale, scratch)
            });
        }
    }
    // The portable kernel refills the padded maps itself.
    scratch.pad_shape = (0, 0);
    Some(batch_dispatch::<false>(
        g,
        w,
        b,
        ys,
        y1s,
        us,
        scale,
        gw,
        gb,
        &mut scratch.pads,
        &mut scratch.losses,
    ))
}

/// True when the CPU runs the AVX2 + FMA kernels.
#[cfg(feature = "train")]
#[inline]
fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// True when [`lc_train_batch`] and [`lc_train_sample`] have a fast kernel for this shape.
#[cfg(feature = "train")]
#[inline]
fn has_fast_training_kernel(g: &LevelGeom) -> bool {
    g.variant == Variant::LocallyConnected
        && (g.nf == 3 || g.nf == 5)
        && (g.h + g.nf - 1) * (g.w + g.nf - 1) <= MAX_PAD
        && g.w % 8 == 0
}

/// True when [`lc_train_batch_adam`] runs for this shape on this CPU: every locally connected
/// shape with AVX2 + FMA (the register-blocked kernel where it applies, the narrow one
/// elsewhere); without them training computes the gradient and steps separately.
#[cfg(feature = "train")]
pub(crate) fn has_fused_adam_kernel(g: &LevelGeom) -> bool {
    g.variant == Variant::LocallyConnected && avx2_fma()
}

/// Scratch of the batched training kernels (sized on first use).
#[cfg(feature = "train")]
#[derive(Default)]
pub(crate) struct TrainScratch {
    /// Every sample's zero-padded input map ...
    pads: Vec<f32>,
    /// ... for this (batch size, padded map size) (zero before the first use).
    pad_shape: (usize, usize),
    /// d loss / d a_t of one 8-lane chunk for every sample: [sample][term][8].
    gt: Vec<f32>,
    /// Squared residuals of one output row for every sample: [sample][x].
    l2: Vec<f32>,
    /// Every sample's sum r^2.
    losses: Vec<f64>,
    /// The narrow kernels' working memory.
    narrow: narrow::Scratch,
}

/// The training data term for locally connected maps narrower than the column kernels' 8
/// lanes (any shape in fact): the samples of the batch are the vector lanes. For each output
/// position, each term's map a_t = W_t * y + B_t of up to [`LANES`] samples at once, the
/// residual, then each weight's gradient as a dot product over the lanes; taps outside the
/// map (zero padding) are skipped, so a 1x1 level costs one tap instead of n_f^2.
/// With AVX2 + FMA: explicit 8-lane code, each weight's products summed lane-wise over the
/// batch and the lanes of eight weights reduced together (one transpose-add for eight sums);
/// the fused variant [`train_batch_adam`] steps each output row's weights with Adam as soon
/// as the row's gradient is complete. Elsewhere a portable version of the same loops.
#[cfg(feature = "train")]
pub(crate) mod narrow {
    use super::{AdamStep, LevelGeom, N_TERMS};

    /// Samples per lane group.
    pub const LANES: usize = 32;
    type Lanes = [f32; LANES];

    /// The narrow kernels' working memory (sized on first use).
    #[derive(Default)]
    pub struct Scratch {
        /// Every lane group's y then y' maps, position-major: [group][2 h w] x lanes (lanes
        /// past the batch zero).
        maps: Vec<Lanes>,
        /// Every lane group's term factors: [group][term] x lanes (1 for the drift, u_j; 0 past
        /// the batch, which zeroes those lanes' residuals).
        mult: Vec<[Lanes; N_TERMS]>,
        /// One output position's (term, tap) pairs' gradients, lane-wise: [term * taps + tap]
        /// x 8 lanes, padded to a multiple of 8 entries.
        acc: Vec<[f32; 8]>,
        /// The in-map taps of one output position: (offset of the weight in its term's block
        /// `(dy * n_f + dx) * w + x`, input position).
        taps: Vec<(usize, usize)>,
        /// The sums of `acc`'s entries.
        sums: Vec<f32>,
        /// One output row's weight gradient (laid out as the row's weights) and bias gradient.
        grow: Vec<f32>,
        gbrow: Vec<f32>,
    }

    /// Lays out the batch's maps and term factors by lane group; returns the group count.
    fn fill(
        g: &LevelGeom,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        s: &mut Scratch,
    ) -> usize {
        let hw = g.h * g.w;
        let groups = ys.len().div_ceil(LANES);
        // Every lane of the batch is written below; those past it must be zero.
        if s.maps.len() != groups * 2 * hw || ys.len() % LANES != 0 {
            s.maps.clear();
            s.maps.resize(groups * 2 * hw, [0.0; LANES]);
        }
        s.mult.clear();
        s.mult.resize(groups, [[0.0; LANES]; N_TERMS]);
        for (i, ((y, y1), u)) in ys.iter().zip(y1s).zip(us).enumerate() {
            let (grp, l) = (i / LANES, i % LANES);
            let (y, y1) = (&y[..hw], &y1[..hw]);
            let maps = &mut s.maps[grp * 2 * hw..(grp + 1) * 2 * hw];
            for p in 0..hw {
                maps[p][l] = y[p];
                maps[hw + p][l] = y1[p];
            }
            let mult = &mut s.mult[grp];
            mult[0][l] = 1.0;
            for j in 0..4 {
                mult[j + 1][l] = u[j];
            }
        }
        groups
    }

    /// Lays out the batch, then `row(r, scratch)` for each output row r in order (each writes
    /// that row's gradient into the scratch and acts on it); returns the sum of their losses.
    #[cfg(target_arch = "x86_64")]
    fn by_rows(
        g: &LevelGeom,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        s: &mut Scratch,
        mut row: impl FnMut(usize, &mut Scratch) -> f64,
    ) -> f64 {
        fill(g, ys, y1s, us, s);
        (0..g.h).map(|r| row(r, s)).sum()
    }

    /// The index ranges of output row `row`'s weights and biases.
    #[cfg(target_arch = "x86_64")]
    fn row_ranges(g: &LevelGeom, row: usize) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let (row_w, row_b) = (N_TERMS * g.nf * g.nf * g.w, N_TERMS * g.w);
        (
            row * row_w..(row + 1) * row_w,
            row * row_b..(row + 1) * row_b,
        )
    }

    /// The lengths every narrow kernel indexes (a panic names a caller's bug, not bad data).
    fn check(g: &LevelGeom, w: &[f32], b: &[f32], ys: &[&[f32]], y1s: &[&[f32]], us: &[[f32; 4]]) {
        assert!(ys.len() == y1s.len() && ys.len() == us.len());
        assert!(w.len() == g.w_len() && b.len() == g.b_len());
        let hw = g.h * g.w;
        assert!(
            ys.iter().chain(y1s).all(|m| m.len() >= hw),
            "maps shorter than the level"
        );
    }

    /// Adds the gradient of 1/2 sum_batch |r|^2 * `scale` over the batch to `gw` and `gb`;
    /// returns sum r^2 (the contract of [`super::lc_train_batch`]).
    #[allow(clippy::too_many_arguments)]
    pub fn train_batch(
        g: &LevelGeom,
        w: &[f32],
        b: &[f32],
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        scale: f32,
        gw: &mut [f32],
        gb: &mut [f32],
        s: &mut Scratch,
    ) -> f64 {
        check(g, w, b, ys, y1s, us);
        assert!(gw.len() == w.len() && gb.len() == b.len());
        #[cfg(target_arch = "x86_64")]
        {
            if super::avx2_fma() {
                return by_rows(g, ys, y1s, us, s, |row, s| {
                    let (rw, rb) = row_ranges(g, row);
                    // SAFETY: the CPU has AVX2 and FMA; `by_rows` laid out the lane groups.
                    let loss = unsafe { avx2::row(g, w, b, row, scale, s) };
                    for (d, &v) in gw[rw].iter_mut().zip(&s.grow) {
                        *d += v;
                    }
                    for (d, &v) in gb[rb].iter_mut().zip(&s.gbrow) {
                        *d += v;
                    }
                    loss
                });
            }
        }
        portable(g, w, b, ys, y1s, us, scale, gw, gb, s)
    }

    /// [`train_batch`]'s gradient (from zero), weight decay added, then one Adam step on `w`,
    /// `b` and their moments, row by row: exactly the separate passes' operations on the same
    /// gradient (zeroed gradient plus the data term, plus decay, then `Unit::adam`'s
    /// expression), so bitwise theirs. Returns sum r^2, or None without AVX2 + FMA.
    #[allow(clippy::too_many_arguments)]
    pub fn train_batch_adam(
        g: &LevelGeom,
        w: &mut [f32],
        b: &mut [f32],
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        scale: f32,
        step: AdamStep,
        (m, v): (&mut [f32], &mut [f32]),
        (mb, vb): (&mut [f32], &mut [f32]),
        s: &mut Scratch,
    ) -> Option<f64> {
        check(g, w, b, ys, y1s, us);
        assert!(m.len() == w.len() && v.len() == w.len());
        assert!(mb.len() == b.len() && vb.len() == b.len());
        #[cfg(target_arch = "x86_64")]
        {
            if super::avx2_fma() {
                return Some(by_rows(g, ys, y1s, us, s, |row, s| {
                    let (rw, rb) = row_ranges(g, row);
                    // SAFETY: the CPU has AVX2 and FMA; `by_rows` laid out the lane groups. A
                    // row reads only its own weights and biases, so stepping them after is safe.
                    unsafe {
                        let loss = avx2::row(g, w, b, row, scale, s);
                        avx2::adam(
                            &mut w[rw.clone()],
                            &s.grow,
                            &mut m[rw.clone()],
                            &mut v[rw],
                            &step,
                            true,
                        );
                        avx2::adam(
                            &mut b[rb.clone()],
                            &s.gbrow,
                            &mut mb[rb.clone()],
                            &mut vb[rb],
                            &step,
                            false,
                        );
                        loss
                    }
                }));
            }
        }
        let _ = (scale, step, m, v, mb, vb, s);
        None
    }

    /// Adam on one row's parameters from its data gradient: the training loop's separate
    /// passes, operation for operation (the gradient starts at zero, `add_decay` adds the
    /// weights' decay, then `Unit::adam`).
    #[inline(always)]
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    fn adam(x: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32], s: &AdamStep, decay: bool) {
        let (b1, b2, c1, c2, lr, eps) = (s.b1, s.b2, s.c1, s.c2, s.lr, s.eps);
        let decay = decay && s.weight_decay > 0.0;
        for (((x, &gr), m), v) in x.iter_mut().zip(grad).zip(m.iter_mut()).zip(v.iter_mut()) {
            let mut g = 0.0f32 + gr;
            if decay {
                g += s.weight_decay * *x;
            }
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *x -= lr * (*m * c1) / ((*v * c2).sqrt() + eps);
        }
    }

    #[cfg(target_arch = "x86_64")]
    mod avx2 {
        use super::{AdamStep, LevelGeom, Scratch, LANES, N_TERMS};
        use std::arch::x86_64::*;

        /// [`super::adam`] compiled for 8 lanes (no contraction into FMAs: bitwise the same).
        ///
        /// # Safety
        /// AVX2 and FMA are available.
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn adam(
            x: &mut [f32],
            grad: &[f32],
            m: &mut [f32],
            v: &mut [f32],
            s: &AdamStep,
            decay: bool,
        ) {
            super::adam(x, grad, m, v, s, decay)
        }

        /// Sums of eight 8-lane vectors: out[j] = sum of v[j]'s lanes.
        #[inline]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn hsum8(v: &[[f32; 8]]) -> [f32; 8] {
            let l = |i: usize| _mm256_loadu_ps(v[i].as_ptr());
            // [a01 a23 b01 b23 | a45 a67 b45 b67], ...
            let t0 = _mm256_hadd_ps(l(0), l(1));
            let t1 = _mm256_hadd_ps(l(2), l(3));
            let t2 = _mm256_hadd_ps(l(4), l(5));
            let t3 = _mm256_hadd_ps(l(6), l(7));
            // [a0-3 b0-3 c0-3 d0-3 | a4-7 b4-7 c4-7 d4-7], the same for e..h
            let u0 = _mm256_hadd_ps(t0, t1);
            let u1 = _mm256_hadd_ps(t2, t3);
            let lo = _mm256_permute2f128_ps::<0x20>(u0, u1);
            let hi = _mm256_permute2f128_ps::<0x31>(u0, u1);
            let mut out = [0.0f32; 8];
            _mm256_storeu_ps(out.as_mut_ptr(), _mm256_add_ps(lo, hi));
            out
        }

        /// One output row: every position's forward pass, residual and gradient over every
        /// lane group; writes the row's weight gradient to `s.grow` and bias gradient to
        /// `s.gbrow` (taps in the zero padding get 0). Returns the row's sum r^2.
        ///
        /// # Safety
        /// AVX2 and FMA are available; `s` holds the lane groups `fill` laid out for `g`;
        /// `w`, `b` have the level's lengths.
        #[target_feature(enable = "avx2,fma")]
        pub(super) unsafe fn row(
            g: &LevelGeom,
            w: &[f32],
            b: &[f32],
            row: usize,
            scale: f32,
            s: &mut Scratch,
        ) -> f64 {
            let (h, wd, nf) = (g.h, g.w, g.nf);
            let (r, hw, block) = (nf / 2, h * wd, nf * nf * wd);
            let row_w = N_TERMS * block;
            let wr = &w[row * row_w..(row + 1) * row_w];
            let groups = s.mult.len();
            assert!(s.maps.len() >= groups * 2 * hw);
            s.grow.clear();
            s.grow.resize(row_w, 0.0);
            s.gbrow.clear();
            s.gbrow.resize(N_TERMS * wd, 0.0);
            let scale = _mm256_set1_ps(scale);
            let mut loss = _mm256_setzero_pd();
            // Input rows row + dy - r inside the map.
            let (dy0, dy1) = (r.saturating_sub(row), nf.min(h + r - row));
            for x in 0..wd {
                let (dx0, dx1) = (r.saturating_sub(x), nf.min(wd + r - x));
                s.taps.clear();
                for dy in dy0..dy1 {
                    for dx in dx0..dx1 {
                        s.taps
                            .push(((dy * nf + dx) * wd + x, (row + dy - r) * wd + x + dx - r));
                    }
                }
                let k = s.taps.len();
                // The first lane group writes the entries, later ones add to them (padding
                // entries are never read back).
                let entries = (N_TERMS * k).next_multiple_of(8);
                if s.acc.len() < entries {
                    s.acc.resize(entries, [0.0; 8]);
                }
                let mut gb_acc = [_mm256_setzero_ps(); N_TERMS];
                let p = row * wd + x;
                for grp in 0..groups {
                    let maps = s.maps.as_ptr().add(grp * 2 * hw) as *const f32;
                    let lanes =
                        |pos: usize, i: usize| _mm256_loadu_ps(maps.add(pos * LANES + 8 * i));
                    let mult = &s.mult[grp];
                    let factor = |t: usize, i: usize| _mm256_loadu_ps(mult[t].as_ptr().add(8 * i));
                    // Forward: each term's map from its bias over the in-map taps.
                    let mut a = [[_mm256_setzero_ps(); 4]; N_TERMS];
                    for (t, at) in a.iter_mut().enumerate() {
                        *at = [_mm256_set1_ps(b[(row * N_TERMS + t) * wd + x]); 4];
                        let wt = &wr[t * block..(t + 1) * block];
                        for &(wo, q) in &s.taps {
                            let wv = _mm256_set1_ps(wt[wo]);
                            for (i, ai) in at.iter_mut().enumerate() {
                                *ai = _mm256_fmadd_ps(wv, lanes(q, i), *ai);
                            }
                        }
                    }
                    // Residual (lanes past the batch have factor 0 for the drift).
                    let mut res = [_mm256_setzero_ps(); 4];
                    for (i, ri) in res.iter_mut().enumerate() {
                        let mut pred = _mm256_add_ps(lanes(p, i), a[0][i]);
                        for (t, at) in a.iter().enumerate().skip(1) {
                            pred = _mm256_add_ps(pred, _mm256_mul_ps(factor(t, i), at[i]));
                        }
                        *ri = _mm256_mul_ps(_mm256_sub_ps(pred, lanes(hw + p, i)), factor(0, i));
                        let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(*ri));
                        let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(*ri));
                        loss = _mm256_fmadd_pd(lo, lo, loss);
                        loss = _mm256_fmadd_pd(hi, hi, loss);
                        *ri = _mm256_mul_ps(*ri, scale);
                    }
                    // Gradient: each term's d loss / d a_t, then every tap's products added
                    // lane-wise.
                    for (t, gb) in gb_acc.iter_mut().enumerate() {
                        let gt: [__m256; 4] =
                            std::array::from_fn(|i| _mm256_mul_ps(res[i], factor(t, i)));
                        *gb = _mm256_add_ps(
                            *gb,
                            _mm256_add_ps(_mm256_add_ps(gt[0], gt[1]), _mm256_add_ps(gt[2], gt[3])),
                        );
                        let acc = &mut s.acc[t * k..(t + 1) * k];
                        for (&(_, q), e) in s.taps.iter().zip(acc.iter_mut()) {
                            let mut v = if grp == 0 {
                                _mm256_mul_ps(gt[0], lanes(q, 0))
                            } else {
                                _mm256_fmadd_ps(gt[0], lanes(q, 0), _mm256_loadu_ps(e.as_ptr()))
                            };
                            for (i, gi) in gt.iter().enumerate().skip(1) {
                                v = _mm256_fmadd_ps(*gi, lanes(q, i), v);
                            }
                            _mm256_storeu_ps(e.as_mut_ptr(), v);
                        }
                    }
                }
                // Eight (term, tap) sums at a time, then into the row's gradient.
                s.sums.clear();
                for chunk in s.acc[..entries].chunks_exact(8) {
                    s.sums.extend_from_slice(&hsum8(chunk));
                }
                for (t, sums) in s.sums.chunks_exact(k).take(N_TERMS).enumerate() {
                    let gt = &mut s.grow[t * block..(t + 1) * block];
                    for (&(wo, _), &v) in s.taps.iter().zip(sums) {
                        gt[wo] = v;
                    }
                }
                let mut gbs = [[0.0f32; 8]; 8];
                for (t, v) in gb_acc.iter().enumerate() {
                    _mm256_storeu_ps(gbs[t].as_mut_ptr(), *v);
                }
                let sums = hsum8(&gbs);
                for t in 0..N_TERMS {
                    s.gbrow[t * wd + x] = sums[t];
                }
            }
            let mut l = [0.0f64; 4];
            _mm256_storeu_pd(l.as_mut_ptr(), loss);
            (l[0] + l[1]) + (l[2] + l[3])
        }
    }

    /// Sum of one lane group in 8 partial sums (vectorisable).
    #[inline(always)]
    fn hsum(v: &Lanes) -> f32 {
        let mut acc = [0.0f32; 8];
        for k in 0..LANES / 8 {
            for i in 0..8 {
                acc[i] += v[k * 8 + i];
            }
        }
        ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
    }

    /// [`train_batch`] without AVX2 + FMA: the same loops in portable code (each weight's
    /// gradient reduced over its lane group at once).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn portable(
        g: &LevelGeom,
        w: &[f32],
        b: &[f32],
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        scale: f32,
        gw: &mut [f32],
        gb: &mut [f32],
        s: &mut Scratch,
    ) -> f64 {
        let (h, wd, nf) = (g.h, g.w, g.nf);
        let (r, hw) = (nf / 2, h * wd);
        let row_w = N_TERMS * nf * nf * wd;
        let groups = fill(g, ys, y1s, us, s);
        let mut loss = 0.0f64;
        for grp in 0..groups {
            let n = (ys.len() - grp * LANES).min(LANES);
            let maps = &s.maps[grp * 2 * hw..(grp + 1) * 2 * hw];
            let mult = &s.mult[grp];
            for row in 0..h {
                // Input rows row + dy - r inside the map.
                let (dy0, dy1) = (r.saturating_sub(row), nf.min(h + r - row));
                let wr = &w[row * row_w..(row + 1) * row_w];
                for x in 0..wd {
                    let (dx0, dx1) = (r.saturating_sub(x), nf.min(wd + r - x));
                    let p = row * wd + x;
                    let mut acc = [[0.0f32; LANES]; N_TERMS];
                    for (t, a) in acc.iter_mut().enumerate() {
                        *a = [b[(row * N_TERMS + t) * wd + x]; LANES];
                        for dy in dy0..dy1 {
                            let q0 = (row + dy - r) * wd;
                            for dx in dx0..dx1 {
                                let wv = wr[((t * nf + dy) * nf + dx) * wd + x];
                                let q = &maps[q0 + x + dx - r];
                                for l in 0..LANES {
                                    a[l] += wv * q[l];
                                }
                            }
                        }
                    }
                    let (y, y1) = (&maps[p], &maps[hw + p]);
                    let mut res = [0.0f32; LANES];
                    for l in 0..LANES {
                        let pred = y[l]
                            + acc[0][l]
                            + mult[1][l] * acc[1][l]
                            + mult[2][l] * acc[2][l]
                            + mult[3][l] * acc[3][l]
                            + mult[4][l] * acc[4][l];
                        // Lanes past the batch have mult[0] = 0.
                        res[l] = (pred - y1[l]) * mult[0][l];
                    }
                    for &v in &res[..n] {
                        loss += (v as f64) * (v as f64);
                    }
                    let gwr = &mut gw[row * row_w..(row + 1) * row_w];
                    for t in 0..N_TERMS {
                        let mut gt = [0.0f32; LANES];
                        for l in 0..LANES {
                            gt[l] = res[l] * scale * mult[t][l];
                        }
                        gb[(row * N_TERMS + t) * wd + x] += hsum(&gt);
                        for dy in dy0..dy1 {
                            let q0 = (row + dy - r) * wd;
                            for dx in dx0..dx1 {
                                let q = &maps[q0 + x + dx - r];
                                let mut m = [0.0f32; LANES];
                                for l in 0..LANES {
                                    m[l] = gt[l] * q[l];
                                }
                                gwr[((t * nf + dy) * nf + dx) * wd + x] += hsum(&m);
                            }
                        }
                    }
                }
            }
        }
        loss
    }
}

/// One Adam step's constants, in f32 exactly as the training loop's separate step computes
/// them, plus the weight decay added to the weights' (not the biases') gradient.
#[cfg(feature = "train")]
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct AdamStep {
    pub b1: f32,
    pub b2: f32,
    /// 1 / (1 - beta1^t) and 1 / (1 - beta2^t).
    pub c1: f32,
    pub c2: f32,
    pub lr: f32,
    pub eps: f32,
    pub weight_decay: f32,
}

/// A whole training iteration of one locally connected (channel, level): the mini-batch's
/// gradient as [`lc_train_batch`] computes it (from zero), weight decay added, then one Adam
/// step on `w`, `b` and their moments, fused so that each parameter and moment passes
/// through the core once per iteration (a weight only feeds its own output pixel, so it can
/// be stepped as soon as its row's forward passes are done). Every operation is the one the
/// separate passes do, in the same order: the result is bitwise theirs.
/// Returns sum r^2, or None when [`has_fused_adam_kernel`] is false.
#[allow(clippy::too_many_arguments)]
#[cfg(feature = "train")]
pub(crate) fn lc_train_batch_adam(
    g: &LevelGeom,
    w: &mut [f32],
    b: &mut [f32],
    ys: &[&[f32]],
    y1s: &[&[f32]],
    us: &[[f32; 4]],
    scale: f32,
    step: AdamStep,
    (m, v): (&mut [f32], &mut [f32]),
    (mb, vb): (&mut [f32], &mut [f32]),
    scratch: &mut TrainScratch,
) -> Option<f64> {
    if !has_fused_adam_kernel(g) {
        return None;
    }
    if !has_fast_training_kernel(g) {
        return narrow::train_batch_adam(
            g,
            w,
            b,
            ys,
            y1s,
            us,
            scale,
            step,
            (m, v),
            (mb, vb),
            &mut scratch.narrow,
        );
    }
    assert!(ys.len() == y1s.len() && ys.len() == us.len());
    assert!(w.len() == g.w_len() && m.len() == w.len() && v.len() == w.len());
    assert!(b.len() == g.b_len() && mb.len() == b.len() && vb.len() == b.len());
    #[cfg(target_arch = "x86_64")]
    {
        let out = blocked::Out {
            w: w.as_mut_ptr(),
            b: b.as_mut_ptr(),
            gw: std::ptr::null_mut(),
            gb: std::ptr::null_mut(),
            m: m.as_mut_ptr(),
            v: v.as_mut_ptr(),
            mb: mb.as_mut_ptr(),
            vb: vb.as_mut_ptr(),
            step,
        };
        // SAFETY: has_fused_adam_kernel checked the CPU's features; the slices have the
        // lengths the kernel indexes (checked above) and are borrowed mutably here.
        Some(unsafe { blocked::dispatch::<true>(g, &out, ys, y1s, us, scale, scratch) })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (w, b, ys, y1s, us, scale, step, m, v, mb, vb, scratch);
        None
    }
}

/// The AVX2 + FMA batched training kernel, register-blocked: for each output row and 8-lane
/// chunk, every sample's forward pass (two samples per weight load, all five terms per input
/// load), then every weight's gradient summed over the batch in registers (five terms times
/// two horizontal taps per pass over the samples) and stored, or stepped by Adam, once.
/// Per lane, each sum runs in the order of [`train_row`]: a term map from its bias over
/// (dy, dx); a gradient from the previous value over the samples in batch order.
#[cfg(all(feature = "train", target_arch = "x86_64"))]
mod blocked {
    use super::{AdamStep, TrainScratch, N_TERMS};
    use crate::bilinear::LevelGeom;
    use std::arch::x86_64::*;

    /// Where the kernel reads parameters and puts results. Without ADAM, `w` and `b` are read
    /// and the gradient is added to `gw`, `gb`; with ADAM, `w`, `b`, `m`, `v`, `mb`, `vb` are
    /// updated in place and `gw`, `gb` are unused.
    pub(super) struct Out {
        pub w: *mut f32,
        pub b: *mut f32,
        pub gw: *mut f32,
        pub gb: *mut f32,
        pub m: *mut f32,
        pub v: *mut f32,
        pub mb: *mut f32,
        pub vb: *mut f32,
        pub step: AdamStep,
    }

    /// # Safety
    /// AVX2 and FMA are available; `out`'s pointers address `g.w_len()` (weights, moments,
    /// gradient) or `g.b_len()` (biases) floats as the mode requires, with no other live
    /// reference to what the mode writes; every map in `ys`, `y1s` has h * w floats.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dispatch<const ADAM: bool>(
        g: &LevelGeom,
        out: &Out,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        scale: f32,
        sc: &mut TrainScratch,
    ) -> f64 {
        match (g.nf, g.w % 32 == 0, g.w % 16 == 0) {
            (5, true, _) => kernel::<5, 32, ADAM>(g, out, ys, y1s, us, scale, sc),
            (5, false, true) => kernel::<5, 16, ADAM>(g, out, ys, y1s, us, scale, sc),
            (5, false, false) => kernel::<5, 8, ADAM>(g, out, ys, y1s, us, scale, sc),
            (_, true, _) => kernel::<3, 32, ADAM>(g, out, ys, y1s, us, scale, sc),
            (_, false, true) => kernel::<3, 16, ADAM>(g, out, ys, y1s, us, scale, sc),
            (_, false, false) => kernel::<3, 8, ADAM>(g, out, ys, y1s, us, scale, sc),
        }
    }

    /// Adam on 8 parameters: exactly `Unit::adam`'s scalar expression, lane-wise (IEEE mul,
    /// add, div and sqrt round alike in scalar and vector form).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn adam8(x: *mut f32, m: *mut f32, v: *mut f32, g: __m256, s: &AdamStep) {
        let b1 = _mm256_set1_ps(s.b1);
        let b2 = _mm256_set1_ps(s.b2);
        let omb1 = _mm256_set1_ps(1.0 - s.b1);
        let omb2 = _mm256_set1_ps(1.0 - s.b2);
        let mv = _mm256_add_ps(
            _mm256_mul_ps(b1, _mm256_loadu_ps(m)),
            _mm256_mul_ps(omb1, g),
        );
        let vv = _mm256_add_ps(
            _mm256_mul_ps(b2, _mm256_loadu_ps(v)),
            _mm256_mul_ps(_mm256_mul_ps(omb2, g), g),
        );
        _mm256_storeu_ps(m, mv);
        _mm256_storeu_ps(v, vv);
        let num = _mm256_mul_ps(
            _mm256_set1_ps(s.lr),
            _mm256_mul_ps(mv, _mm256_set1_ps(s.c1)),
        );
        let den = _mm256_add_ps(
            _mm256_sqrt_ps(_mm256_mul_ps(vv, _mm256_set1_ps(s.c2))),
            _mm256_set1_ps(s.eps),
        );
        _mm256_storeu_ps(
            x,
            _mm256_sub_ps(_mm256_loadu_ps(x), _mm256_div_ps(num, den)),
        );
    }

    /// Hint the cache to fetch the line holding `p` (any address: a prefetch never faults).
    #[inline(always)]
    fn prefetch(p: *const f32) {
        // SAFETY: prefetch is a hint with no memory-safety requirements on the address.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p as *const i8) };
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn kernel<const NF: usize, const N: usize, const ADAM: bool>(
        g: &LevelGeom,
        out: &Out,
        ys: &[&[f32]],
        y1s: &[&[f32]],
        us: &[[f32; 4]],
        scale: f32,
        sc: &mut TrainScratch,
    ) -> f64 {
        let (h, wd) = (g.h, g.w);
        let pw = wd + NF - 1;
        let plane = (h + NF - 1) * pw;
        let r = NF / 2;
        let row_w = N_TERMS * NF * NF * wd;
        let row_b = N_TERMS * wd;
        let bs = ys.len();
        assert!(plane <= super::MAX_PAD && wd % N == 0 && N % 8 == 0);
        assert!(ys.iter().chain(y1s).all(|y| y.len() == h * wd));
        // The borders stay zero from the first fill: later calls of the same shape only
        // overwrite the interiors.
        if sc.pad_shape != (bs, plane) {
            sc.pads.clear();
            sc.pads.resize(bs * plane, 0.0);
            sc.pad_shape = (bs, plane);
        }
        for (pad, y) in sc.pads.chunks_exact_mut(plane).zip(ys) {
            for row in 0..h {
                pad[(row + r) * pw + r..(row + r) * pw + r + wd]
                    .copy_from_slice(&y[row * wd..(row + 1) * wd]);
            }
        }
        // Fully written before they are read (per chunk and per row).
        sc.gt.resize(bs * N_TERMS * 8, 0.0);
        sc.l2.resize(bs * wd, 0.0);
        sc.losses.clear();
        sc.losses.resize(bs, 0.0);
        let pads = sc.pads.as_ptr();
        let gt = sc.gt.as_mut_ptr();
        let l2 = sc.l2.as_mut_ptr();
        let uts: Vec<[__m256; N_TERMS]> = us
            .iter()
            .map(|u| {
                [
                    _mm256_set1_ps(1.0),
                    _mm256_set1_ps(u[0]),
                    _mm256_set1_ps(u[1]),
                    _mm256_set1_ps(u[2]),
                    _mm256_set1_ps(u[3]),
                ]
            })
            .collect();
        let vscale = _mm256_set1_ps(scale);
        let decay = _mm256_set1_ps(out.step.weight_decay);
        let with_decay = out.step.weight_decay > 0.0;
        for row in 0..h {
            let wr = out.w.add(row * row_w);
            let br = out.b.add(row * row_b);
            for xv in (0..wd).step_by(8) {
                // Residual and d loss / d a_t of sample s from its term maps `a`.
                let finish = |s: usize, a: &[__m256; N_TERMS]| {
                    let yr = _mm256_loadu_ps(ys[s].as_ptr().add(row * wd + xv));
                    let y1r = _mm256_loadu_ps(y1s[s].as_ptr().add(row * wd + xv));
                    let ut = &uts[s];
                    let mut pred = _mm256_add_ps(yr, a[0]);
                    for j in 0..4 {
                        pred = _mm256_fmadd_ps(ut[j + 1], a[j + 1], pred);
                    }
                    let res = _mm256_sub_ps(pred, y1r);
                    _mm256_storeu_ps(l2.add(s * wd + xv), _mm256_mul_ps(res, res));
                    let rs = _mm256_mul_ps(res, vscale);
                    for (t, &u) in ut.iter().enumerate() {
                        _mm256_storeu_ps(gt.add((s * N_TERMS + t) * 8), _mm256_mul_ps(rs, u));
                    }
                };
                if ADAM {
                    // This chunk's moments, needed once the forward passes below are done.
                    for k in 0..N_TERMS * NF * NF {
                        let o = row * row_w + k * wd + xv;
                        prefetch(out.m.add(o));
                        prefetch(out.v.add(o));
                    }
                }
                // Forward, two samples per weight load.
                let mut s = 0;
                while s < bs {
                    let two = s + 1 < bs;
                    let p0 = pads.add(s * plane + row * pw + xv);
                    let p1 = if two { p0.add(plane) } else { p0 };
                    let mut a0: [__m256; N_TERMS] =
                        std::array::from_fn(|t| _mm256_loadu_ps(br.add(t * wd + xv)));
                    let mut a1 = a0;
                    for dy in 0..NF {
                        for dx in 0..NF {
                            let y0 = _mm256_loadu_ps(p0.add(dy * pw + dx));
                            let y1 = _mm256_loadu_ps(p1.add(dy * pw + dx));
                            for t in 0..N_TERMS {
                                let wv =
                                    _mm256_loadu_ps(wr.add(((t * NF + dy) * NF + dx) * wd + xv));
                                a0[t] = _mm256_fmadd_ps(wv, y0, a0[t]);
                                a1[t] = _mm256_fmadd_ps(wv, y1, a1[t]);
                            }
                        }
                    }
                    finish(s, &a0);
                    if two {
                        finish(s + 1, &a1);
                    }
                    s += 2;
                }
                // Biases: d loss / d b_t summed over the batch.
                for t in 0..N_TERMS {
                    let o = row * row_b + t * wd + xv;
                    let mut acc = if ADAM {
                        _mm256_setzero_ps()
                    } else {
                        _mm256_loadu_ps(out.gb.add(o))
                    };
                    for s in 0..bs {
                        acc = _mm256_add_ps(acc, _mm256_loadu_ps(gt.add((s * N_TERMS + t) * 8)));
                    }
                    if ADAM {
                        adam8(out.b.add(o), out.mb.add(o), out.vb.add(o), acc, &out.step);
                    } else {
                        _mm256_storeu_ps(out.gb.add(o), acc);
                    }
                }
                // Weights: five terms times two taps per pass over the batch.
                let at = Chunk {
                    row,
                    xv,
                    row_w,
                    pw,
                    plane,
                    bs,
                    pads,
                    gt,
                };
                for dy in 0..NF {
                    let mut dx = 0;
                    while dx + 2 <= NF {
                        weights::<NF, 2, ADAM>(&at, out, dy, dx, decay, with_decay);
                        dx += 2;
                    }
                    if dx < NF {
                        weights::<NF, 1, ADAM>(&at, out, dy, dx, decay, with_decay);
                    }
                }
            }
            // This row's squared residuals, summed per N-lane chunk as train_row sums them.
            for (s, loss) in sc.losses.iter_mut().enumerate() {
                for x0 in (0..wd).step_by(N) {
                    let l: [f32; N] = std::array::from_fn(|i| *l2.add(s * wd + x0 + i));
                    *loss += l.iter().map(|&v| v as f64).sum::<f64>();
                }
            }
        }
        sc.losses.iter().fold(0.0, |acc, &l| acc + l)
    }

    /// One row's 8-lane chunk in the padded inputs and the batch's term gradients.
    struct Chunk {
        row: usize,
        xv: usize,
        row_w: usize,
        pw: usize,
        plane: usize,
        bs: usize,
        pads: *const f32,
        gt: *const f32,
    }

    /// The batch's gradient of the weights of taps (dy, dx..dx + K) of all five terms at one
    /// chunk, summed over the samples in registers, then stored or stepped.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn weights<const NF: usize, const K: usize, const ADAM: bool>(
        c: &Chunk,
        out: &Out,
        dy: usize,
        dx: usize,
        decay: __m256,
        with_decay: bool,
    ) {
        let wd = c.pw + 1 - NF;
        let off = |t: usize, k: usize| c.row * c.row_w + ((t * NF + dy) * NF + dx + k) * wd + c.xv;
        let mut acc = [[_mm256_setzero_ps(); K]; N_TERMS];
        for (t, a) in acc.iter_mut().enumerate() {
            for (k, a) in a.iter_mut().enumerate() {
                let o = off(t, k);
                if ADAM {
                    // The next row's weights, read by its forward passes.
                    prefetch(out.w.wrapping_add(o + c.row_w));
                } else {
                    *a = _mm256_loadu_ps(out.gw.add(o));
                }
            }
        }
        for s in 0..c.bs {
            let p = c.pads.add(s * c.plane + (c.row + dy) * c.pw + c.xv + dx);
            let y: [__m256; K] = std::array::from_fn(|k| _mm256_loadu_ps(p.add(k)));
            for (t, a) in acc.iter_mut().enumerate() {
                let gv = _mm256_loadu_ps(c.gt.add((s * N_TERMS + t) * 8));
                for k in 0..K {
                    a[k] = _mm256_fmadd_ps(gv, y[k], a[k]);
                }
            }
        }
        for (t, a) in acc.iter().enumerate() {
            for (k, &a) in a.iter().enumerate() {
                let o = off(t, k);
                if ADAM {
                    let x = out.w.add(o);
                    let gr = if with_decay {
                        _mm256_add_ps(a, _mm256_mul_ps(decay, _mm256_loadu_ps(x)))
                    } else {
                        a
                    };
                    adam8(x, out.m.add(o), out.v.add(o), gr, &out.step);
                } else {
                    _mm256_storeu_ps(out.gw.add(o), a);
                }
            }
        }
    }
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

    /// `n` values uniform in `range`.
    fn uniform(rng: &mut ChaCha8Rng, n: usize, range: std::ops::Range<f32>) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(range.clone())).collect()
    }

    /// A locally connected `h` x `wd` level of neighbourhood `nf` with weights and biases
    /// uniform in [-0.3, 0.3) (weights drawn first).
    fn random_level(
        rng: &mut ChaCha8Rng,
        h: usize,
        wd: usize,
        nf: usize,
    ) -> (LevelGeom, Vec<f32>, Vec<f32>) {
        let g = LevelGeom {
            h,
            w: wd,
            nf,
            variant: Variant::LocallyConnected,
        };
        let w = uniform(rng, g.w_len(), -0.3..0.3);
        let b = uniform(rng, g.b_len(), -0.3..0.3);
        (g, w, b)
    }

    /// A batch of `bs` training samples of level `g`: all maps y, then all next maps y1
    /// (uniform in [-2, 2)), then all actions (uniform in [-1, 1)).
    #[cfg(feature = "train")]
    struct Batch {
        ys: Vec<Vec<f32>>,
        y1s: Vec<Vec<f32>>,
        us: Vec<[f32; 4]>,
    }

    #[cfg(feature = "train")]
    impl Batch {
        fn random(rng: &mut ChaCha8Rng, g: &LevelGeom, bs: usize) -> Self {
            let hw = g.h * g.w;
            let ys = (0..bs).map(|_| uniform(rng, hw, -2.0..2.0)).collect();
            let y1s = (0..bs).map(|_| uniform(rng, hw, -2.0..2.0)).collect();
            let us = (0..bs)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            Self { ys, y1s, us }
        }

        /// The maps y and y1 as the batched kernels take them.
        fn slices(&self) -> (Vec<&[f32]>, Vec<&[f32]>) {
            (
                self.ys.iter().map(|v| v.as_slice()).collect(),
                self.y1s.iter().map(|v| v.as_slice()).collect(),
            )
        }

        /// A per-sample reference over the batch: `sample(y, y1, u, gt, gw, gb)` summed from
        /// zeroed gradients, in sample order; returns (the summed loss, gw, gb).
        fn per_sample_loop(
            &self,
            g: &LevelGeom,
            mut sample: impl FnMut(&[f32], &[f32], &[f32; 4], &mut [f32], &mut [f32], &mut [f32]) -> f64,
        ) -> (f64, Vec<f32>, Vec<f32>) {
            let (mut gw, mut gb, mut gt) = (
                vec![0.0f32; g.w_len()],
                vec![0.0f32; g.b_len()],
                vec![0.0f32; g.b_len()],
            );
            let mut loss = 0.0f64;
            for s in 0..self.us.len() {
                loss += sample(
                    &self.ys[s],
                    &self.y1s[s],
                    &self.us[s],
                    &mut gt,
                    &mut gw,
                    &mut gb,
                );
            }
            (loss, gw, gb)
        }
    }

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
            let (g, w, b) = random_level(&mut rng, h, wd, nf);
            let y = uniform(&mut rng, h * wd, -2.0..2.0);
            let ys = uniform(&mut rng, h * wd, -2.0..2.0);
            // Without a window and under one (random positive square-root weights).
            let win = uniform(&mut rng, h * wd, 0.0..2.0);
            for sw in [None, Some(win.as_slice())] {
                let want = channel_terms_generic(&g, &w, &b, &y, &ys, sw);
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
                let mut maps = vec![f32::NAN; N_TERMS * h * wd];
                match lc_terms(&g, &w, &b, &y, &ys, sw, Some(&mut maps)) {
                    Some(got) => {
                        fast_shapes += 1;
                        check(&got, "runtime-selected");
                        check(
                            &dispatch::<false>(&g, &w, &b, &y, &ys, sw, None),
                            "baseline",
                        );
                        // The kept term maps are the generic forward pass's.
                        crate::bilinear::forward(&g, &w, &b, &y, |p, a| {
                            for t in 0..N_TERMS {
                                let m = maps[t * h * wd + p];
                                assert!(
                                    (m - a[t]).abs() <= 1e-5 * (1.0 + a[t].abs()),
                                    "{h}x{wd} nf{nf}: map {t} at {p}: {m} vs {}",
                                    a[t]
                                );
                            }
                        });
                    }
                    None => assert!(
                        wd % 8 != 0 || !(nf == 3 || nf == 5),
                        "{h}x{wd} nf{nf} should be fast"
                    ),
                }
            }
        }
        assert_eq!(fast_shapes, 14);
    }

    /// The generic passes for one sample: forward, residual, then backward from the term
    /// gradients (written into `gt`) added to `gw` and `gb`; returns sum r^2.
    #[cfg(feature = "train")]
    #[allow(clippy::too_many_arguments)]
    fn generic_sample(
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
        use crate::bilinear::{backward, forward};
        let mut loss = 0.0f64;
        forward(g, w, b, y, |p, a| {
            let r = y[p] + a[0] + u[0] * a[1] + u[1] * a[2] + u[2] * a[3] + u[3] * a[4] - y1[p];
            loss += (r as f64).powi(2);
            gt[g.b_index(0, p)] = r * scale;
            for j in 0..4 {
                gt[g.b_index(j + 1, p)] = r * scale * u[j];
            }
        });
        backward(g, gt, y, gw, gb);
        loss
    }

    #[cfg(feature = "train")]
    #[test]
    fn fast_training_sample_matches_the_generic_passes() {
        let mut rng = ChaCha8Rng::seed_from_u64(81);
        for &(h, wd, nf) in &[(32, 32, 5), (16, 16, 5), (8, 8, 5), (6, 24, 3)] {
            let (g, w, b) = random_level(&mut rng, h, wd, nf);
            let y = uniform(&mut rng, h * wd, -2.0..2.0);
            let y1 = uniform(&mut rng, h * wd, -2.0..2.0);
            let u = [0.3f32, -0.8, 0.5, 0.1];
            let scale = 0.25;
            // Generic: forward, residual, backward (starting from nonzero gradients).
            let init_w = uniform(&mut rng, g.w_len(), -0.1..0.1);
            let init_b = uniform(&mut rng, g.b_len(), -0.1..0.1);
            let (mut gt0, mut gw0, mut gb0) =
                (vec![0.0f32; g.b_len()], init_w.clone(), init_b.clone());
            let loss0 =
                generic_sample(&g, &w, &b, &y, &y1, &u, scale, &mut gt0, &mut gw0, &mut gb0);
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
    fn narrow_training_kernel_matches_the_generic_passes() {
        let mut rng = ChaCha8Rng::seed_from_u64(83);
        // The native-resolution levels (4x4, 2x2, 1x1), odd shapes, and one the column
        // kernels also cover (8x8), with a batch inside one lane group and one across two.
        for &(h, wd, nf, bs) in &[
            (4, 4, 5, 32),
            (2, 2, 5, 5),
            (1, 1, 5, 37),
            (3, 5, 3, 9),
            (8, 8, 5, 33),
            (4, 12, 5, 3),
        ] {
            let (g, w, b) = random_level(&mut rng, h, wd, nf);
            let batch = Batch::random(&mut rng, &g, bs);
            let (yr, y1r) = batch.slices();
            let scale = 1.0 / bs as f32;
            let (loss0, gw0, gb0) = batch.per_sample_loop(&g, |y, y1, u, gt, gw, gb| {
                generic_sample(&g, &w, &b, y, y1, u, scale, gt, gw, gb)
            });
            let close = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .all(|(x, y)| (x - y).abs() <= 1e-5 * (1.0 + y.abs()))
            };
            let mut scratch = narrow::Scratch::default();
            // The portable loops (the kernel of CPUs without AVX2 + FMA) are checked here
            // too; the dispatched kernel's results feed the fused step's check below.
            type Kernel = fn(
                &LevelGeom,
                &[f32],
                &[f32],
                &[&[f32]],
                &[&[f32]],
                &[[f32; 4]],
                f32,
                &mut [f32],
                &mut [f32],
                &mut narrow::Scratch,
            ) -> f64;
            let kernels: [(&str, Kernel); 2] = [
                ("portable", narrow::portable),
                ("dispatched", narrow::train_batch),
            ];
            let (mut gw1, mut gb1, mut loss1) = (Vec::new(), Vec::new(), 0.0);
            for (name, kernel) in kernels {
                let (mut gw, mut gb) = (vec![0.0f32; g.w_len()], vec![0.0f32; g.b_len()]);
                let loss = kernel(
                    &g,
                    &w,
                    &b,
                    &yr,
                    &y1r,
                    &batch.us,
                    scale,
                    &mut gw,
                    &mut gb,
                    &mut scratch,
                );
                assert!(
                    (loss0 - loss).abs() <= 1e-5 * loss0,
                    "{name} {h}x{wd}: loss {loss0} vs {loss}"
                );
                assert!(
                    close(&gb, &gb0),
                    "{name} {h}x{wd} nf{nf}: bias gradients differ"
                );
                assert!(
                    close(&gw, &gw0),
                    "{name} {h}x{wd} nf{nf}: weight gradients differ"
                );
                (gw1, gb1, loss1) = (gw, gb, loss);
            }
            // The fused step: bitwise the gradient above (from zero) plus decay, then Adam
            // (`Unit::adam`'s expression), on weights, biases and both moments.
            let step = AdamStep {
                b1: 0.9,
                b2: 0.999,
                c1: 1.0 / (1.0 - 0.9f32 * 0.9),
                c2: 1.0 / (1.0 - 0.999f32 * 0.999),
                lr: 1e-3,
                eps: 1e-8,
                weight_decay: 5e-4,
            };
            let moments = |n: usize, rng: &mut ChaCha8Rng| -> (Vec<f32>, Vec<f32>) {
                (uniform(rng, n, -0.01..0.01), uniform(rng, n, 0.0..1e-4))
            };
            let (m0, v0) = moments(g.w_len(), &mut rng);
            let (mb0, vb0) = moments(g.b_len(), &mut rng);
            let separate = |x: &mut [f32], gr: &[f32], m: &mut [f32], v: &mut [f32], d: f32| {
                for i in 0..x.len() {
                    let mut g = 0.0f32 + gr[i];
                    if d > 0.0 {
                        g += d * x[i];
                    }
                    m[i] = step.b1 * m[i] + (1.0 - step.b1) * g;
                    v[i] = step.b2 * v[i] + (1.0 - step.b2) * g * g;
                    x[i] -= step.lr * (m[i] * step.c1) / ((v[i] * step.c2).sqrt() + step.eps);
                }
            };
            let (mut ws, mut bs_, mut ms, mut vs, mut mbs, mut vbs) = (
                w.clone(),
                b.clone(),
                m0.clone(),
                v0.clone(),
                mb0.clone(),
                vb0.clone(),
            );
            separate(&mut ws, &gw1, &mut ms, &mut vs, step.weight_decay);
            separate(&mut bs_, &gb1, &mut mbs, &mut vbs, 0.0);
            let (mut wf, mut bf, mut mf, mut vf, mut mbf, mut vbf) =
                (w.clone(), b.clone(), m0, v0, mb0, vb0);
            if let Some(lf) = narrow::train_batch_adam(
                &g,
                &mut wf,
                &mut bf,
                &yr,
                &y1r,
                &batch.us,
                scale,
                step,
                (&mut mf, &mut vf),
                (&mut mbf, &mut vbf),
                &mut scratch,
            ) {
                assert_eq!(lf.to_bits(), loss1.to_bits(), "{h}x{wd}: fused loss");
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert!(
                    bits(&wf) == bits(&ws) && bits(&mf) == bits(&ms) && bits(&vf) == bits(&vs),
                    "{h}x{wd} nf{nf}: fused weights differ from the separate passes"
                );
                assert!(
                    bits(&bf) == bits(&bs_) && bits(&mbf) == bits(&mbs) && bits(&vbf) == bits(&vbs),
                    "{h}x{wd} nf{nf}: fused biases differ from the separate passes"
                );
                assert!(wf != w, "the step moved the weights");
            } else {
                assert!(!avx2_fma(), "the fused narrow step exists with AVX2 + FMA");
            }
            // Weights whose every tap lies in the zero padding get no gradient.
            if (h, wd) == (1, 1) {
                let nonzero = gw1.iter().filter(|v| **v != 0.0).count();
                assert_eq!(nonzero, N_TERMS, "1x1: only the centre tap of each term");
            }
            // Through the dispatcher: narrow shapes take this kernel, not None.
            if wd % 8 != 0 {
                let (mut gw2, mut gb2) = (vec![0.0f32; g.w_len()], vec![0.0f32; g.b_len()]);
                let l2 = lc_train_batch(
                    &g,
                    &w,
                    &b,
                    &yr,
                    &y1r,
                    &batch.us,
                    scale,
                    &mut gw2,
                    &mut gb2,
                    &mut TrainScratch::default(),
                )
                .expect("narrow shapes have a batched kernel");
                assert_eq!(l2.to_bits(), loss1.to_bits());
                assert_eq!(gw2, gw1);
            }
        }
    }

    #[cfg(feature = "train")]
    #[test]
    fn batched_training_kernel_equals_the_per_sample_loop_bitwise() {
        let mut rng = ChaCha8Rng::seed_from_u64(82);
        for &(h, wd, nf) in &[(32, 32, 5), (16, 16, 5), (8, 8, 5), (6, 24, 3)] {
            let (g, w, b) = random_level(&mut rng, h, wd, nf);
            let bs = 5;
            let batch = Batch::random(&mut rng, &g, bs);
            let (yr, y1r) = batch.slices();
            let (loss0, gw0, gb0) = batch.per_sample_loop(&g, |y, y1, u, gt, gw, gb| {
                lc_train_sample(&g, &w, &b, y, y1, u, 0.2, gt, gw, gb).unwrap()
            });
            let (mut gw1, mut gb1) = (vec![0.0; g.w_len()], vec![0.0; g.b_len()]);
            let loss1 = lc_train_batch(
                &g,
                &w,
                &b,
                &yr,
                &y1r,
                &batch.us,
                0.2,
                &mut gw1,
                &mut gb1,
                &mut TrainScratch::default(),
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
