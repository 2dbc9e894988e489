//! Feature maps y = h(x), per-channel standardization and the multiscale pyramid (SPEC section 2).
//!
//! Layout: a [`FeatureMaps`] is C x H x W, row-major (channel, row, column). Pixel features are
//! raw 0..255 RGB block means (the authors did not rescale them); deep features arrive from
//! Python in the same type. A [`FeaturePyramid`] holds L levels (32, 16, 8 by default), each a
//! 2x2 mean pool of the *standardized* level below (the authors standardize the 32x32 map, then
//! pool). Everything indexed by (channel c, level l) uses the flat index `k = l * C + c`
//! ([`cl_index`]).

use crate::error::{invalid, shape_err, Result};

/// Side length of the finest feature map (SPEC section 2: every extractor gives 32x32).
pub const FEATURE_SIZE: usize = 32;
/// Number of pyramid levels (SPEC section 2: 32x32, 16x16, 8x8).
pub const DEFAULT_LEVELS: usize = 3;
/// A channel whose population std over the data set is at most this is constant: its std is
/// replaced by 1 (see [`Standardizer::fit`]).
pub const MIN_STD: f64 = 1e-6;

/// Flat index of (channel `c`, level `l`) among `channels` channels: `k = l * C + c`.
/// This order is fixed for the whole project (theta, ChannelTerms, model files).
pub const fn cl_index(c: usize, l: usize, channels: usize) -> usize {
    l * channels + c
}

/// Inverse of [`cl_index`]: `(c, l)` of flat index `k`.
pub const fn cl_of(k: usize, channels: usize) -> (usize, usize) {
    (k % channels, k / channels)
}

/// A stack of C feature maps of H x W, row-major (channel, row, column).
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureMaps {
    /// Number of channels C.
    pub channels: usize,
    /// Rows H.
    pub height: usize,
    /// Columns W.
    pub width: usize,
    /// C * H * W values, index `(c * H + y) * W + x`.
    pub data: Vec<f32>,
}

impl FeatureMaps {
    /// Wrap `data` (C x H x W, row-major); its length must be C * H * W and every size > 0.
    pub fn new(channels: usize, height: usize, width: usize, data: Vec<f32>) -> Result<Self> {
        let maps = Self {
            channels,
            height,
            width,
            data,
        };
        maps.check()?;
        Ok(maps)
    }

    /// All-zero maps.
    pub fn zeros(channels: usize, height: usize, width: usize) -> Self {
        Self {
            channels,
            height,
            width,
            data: vec![0.0; channels * height * width],
        }
    }

    /// Check that the sizes are positive and match the data length.
    pub fn check(&self) -> Result<()> {
        if self.channels == 0 || self.height == 0 || self.width == 0 {
            return Err(invalid(
                "feature maps",
                format!(
                    "sizes must be positive, got {}x{}x{}",
                    self.channels, self.height, self.width
                ),
            ));
        }
        let n = self.channels * self.height * self.width;
        if self.data.len() != n {
            return Err(shape_err(
                format!(
                    "feature maps {}x{}x{} data length",
                    self.channels, self.height, self.width
                ),
                n,
                self.data.len(),
            ));
        }
        Ok(())
    }

    /// H * W, the size |y_c| of one channel map.
    pub fn plane(&self) -> usize {
        self.height * self.width
    }

    /// Channel `c` as an H*W row-major slice.
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.plane();
        &self.data[c * n..(c + 1) * n]
    }

    /// Channel `c`, mutable.
    pub fn channel_mut(&mut self, c: usize) -> &mut [f32] {
        let n = self.plane();
        &mut self.data[c * n..(c + 1) * n]
    }

    /// Value at (channel, row, column).
    pub fn get(&self, c: usize, y: usize, x: usize) -> f32 {
        self.data[(c * self.height + y) * self.width + x]
    }

    /// (C, H, W) as a tuple.
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.channels, self.height, self.width)
    }

    /// Error unless `self` has shape `(c, h, w)`.
    pub(crate) fn expect_shape(&self, what: &str, c: usize, h: usize, w: usize) -> Result<()> {
        if self.shape() != (c, h, w) || self.data.len() != c * h * w {
            return Err(shape_err(
                what,
                format!("{c}x{h}x{w}"),
                format!(
                    "{}x{}x{} ({} values)",
                    self.channels,
                    self.height,
                    self.width,
                    self.data.len()
                ),
            ));
        }
        Ok(())
    }
}

/// Pixel features (SPEC section 2): RGB block means down to 32x32, C = 3, raw 0..255 values.
/// `rgb` is row-major interleaved RGB of `width` x `height`; both must be positive multiples of 32.
pub fn pixel_features(rgb: &[u8], width: usize, height: usize) -> Result<FeatureMaps> {
    let mut out = FeatureMaps::zeros(3, FEATURE_SIZE, FEATURE_SIZE);
    pixel_features_into(rgb, width, height, &mut out)?;
    Ok(out)
}

/// [`pixel_features`] into preallocated 3x32x32 maps (allocation-free).
pub fn pixel_features_into(
    rgb: &[u8],
    width: usize,
    height: usize,
    out: &mut FeatureMaps,
) -> Result<()> {
    check_blocks(rgb, width, height, FEATURE_SIZE)?;
    out.expect_shape("pixel feature output", 3, FEATURE_SIZE, FEATURE_SIZE)?;
    let scale = 1.0 / ((width / FEATURE_SIZE) * (height / FEATURE_SIZE)) as f32;
    block_sums(rgb, width, height, FEATURE_SIZE, |k, s| {
        out.data[k] = s as f32 * scale
    });
    Ok(())
}

/// RGB block means down to `size` x `size` as bytes, rounded half up (the integer mean
/// `(sum + n / 2) / n` of each block of n pixels), channels first: 3 x `size` x `size`.
/// The same blocks as [`pixel_features`] (which keeps the means unrounded, at 32); `width`
/// and `height` must be positive multiples of `size`. Images a policy sees at a lower
/// resolution than the camera's (the TRPO baselines' pixel observations).
pub fn block_means_u8(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Vec<u8>> {
    check_blocks(rgb, width, height, size)?;
    let n = ((width / size) * (height / size)) as u32;
    let mut out = vec![0u8; 3 * size * size];
    // A mean of bytes rounds to at most 255.
    block_sums(rgb, width, height, size, |k, s| {
        out[k] = ((s + n / 2) / n) as u8
    });
    Ok(out)
}

/// Whether `rgb` is `width` x `height` interleaved RGB that divides into `size` x `size` blocks.
fn check_blocks(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<()> {
    if size == 0 || width == 0 || height == 0 || width % size != 0 || height % size != 0 {
        return Err(invalid(
            "image size",
            format!("{width}x{height} must be a positive multiple of {size} in each direction"),
        ));
    }
    if rgb.len() != width * height * 3 {
        return Err(shape_err(
            format!("RGB image {width}x{height} byte count"),
            width * height * 3,
            rgb.len(),
        ));
    }
    Ok(())
}

/// The exact integer sum of every channel of every block of the `size` x `size` grid over a
/// checked image, handed to `emit` with its flat index `(c * size + by) * size + bx`
/// (channels first); no allocation.
fn block_sums(
    rgb: &[u8],
    width: usize,
    height: usize,
    size: usize,
    mut emit: impl FnMut(usize, u32),
) {
    let (fx, fy) = (width / size, height / size);
    let plane = size * size;
    for by in 0..size {
        for bx in 0..size {
            let mut s = [0u32; 3];
            for row in by * fy..(by + 1) * fy {
                let line = &rgb[(row * width + bx * fx) * 3..(row * width + (bx + 1) * fx) * 3];
                for px in line.chunks_exact(3) {
                    s[0] += px[0] as u32;
                    s[1] += px[1] as u32;
                    s[2] += px[2] as u32;
                }
            }
            for (c, &v) in s.iter().enumerate() {
                emit(c * plane + by * size + bx, v);
            }
        }
    }
}

/// Per-channel standardization (y - mean_c) / std_c, with statistics over a training set.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Standardizer {
    /// Mean of each channel.
    pub mean: Vec<f32>,
    /// Population standard deviation of each channel (constant channels: 1, see [`Standardizer::fit`]).
    pub std: Vec<f32>,
}

impl Standardizer {
    /// Fit mean and population std per channel over all maps (every map the same shape).
    ///
    /// The authors used no epsilon. We keep that for every channel that varies, but a channel
    /// whose std is at most [`MIN_STD`] (e.g. a dead ReLU channel of a deep layer) gets std = 1
    /// so that it standardizes to 0 instead of NaN. Statistics accumulate in f64 (Chan's
    /// pairwise merge of per-map means and squared deviations), so large data sets do not lose
    /// precision. An empty set or a non-finite value is an error.
    pub fn fit<M: std::borrow::Borrow<FeatureMaps>>(
        maps: impl IntoIterator<Item = M>,
    ) -> Result<Self> {
        let mut n_tot = 0.0f64;
        let mut mean: Vec<f64> = Vec::new();
        let mut m2: Vec<f64> = Vec::new();
        let mut shape = None;
        for (i, m) in maps.into_iter().enumerate() {
            let m = m.borrow();
            m.check()?;
            match shape {
                None => {
                    shape = Some(m.shape());
                    mean = vec![0.0; m.channels];
                    m2 = vec![0.0; m.channels];
                }
                Some((c, h, w)) => {
                    m.expect_shape(&format!("feature maps #{i} for the standardizer"), c, h, w)?
                }
            }
            let nb = m.plane() as f64;
            for c in 0..m.channels {
                let ch = m.channel(c);
                let mb = ch.iter().map(|&v| v as f64).sum::<f64>() / nb;
                if !mb.is_finite() {
                    return Err(invalid(
                        "feature maps for the standardizer",
                        format!("map #{i} channel {c} holds a non-finite value"),
                    ));
                }
                let m2b: f64 = ch.iter().map(|&v| (v as f64 - mb).powi(2)).sum();
                let n = n_tot + nb;
                let delta = mb - mean[c];
                mean[c] += delta * nb / n;
                m2[c] += m2b + delta * delta * n_tot * nb / n;
            }
            n_tot += m.plane() as f64;
        }
        if shape.is_none() {
            return Err(invalid("standardizer data", "no feature maps given"));
        }
        let std = m2
            .iter()
            .map(|&s| {
                let sd = (s / n_tot).sqrt();
                if sd <= MIN_STD {
                    1.0
                } else {
                    sd as f32
                }
            })
            .collect();
        Ok(Self {
            mean: mean.iter().map(|&v| v as f32).collect(),
            std,
        })
    }

    /// Identity standardizer (mean 0, std 1) for `channels` channels.
    pub fn identity(channels: usize) -> Self {
        Self {
            mean: vec![0.0; channels],
            std: vec![1.0; channels],
        }
    }

    /// Number of channels.
    pub fn channels(&self) -> usize {
        self.mean.len()
    }

    /// Check that mean and std have one finite entry per channel and std > 0.
    pub fn check(&self) -> Result<()> {
        if self.mean.len() != self.std.len() || self.mean.is_empty() {
            return Err(shape_err(
                "standardizer std length (= mean length, > 0)",
                self.mean.len(),
                self.std.len(),
            ));
        }
        for (c, (&m, &s)) in self.mean.iter().zip(&self.std).enumerate() {
            if !m.is_finite() || !s.is_finite() || s <= 0.0 {
                return Err(invalid(
                    "standardizer",
                    format!("channel {c}: mean {m}, std {s} (need finite, std > 0)"),
                ));
            }
        }
        Ok(())
    }

    /// [`Standardizer::check`], then the channel count must be `channels` (a model's; `what`
    /// names the count in the error).
    pub(crate) fn check_for(&self, channels: usize, what: &str) -> Result<()> {
        self.check()?;
        if self.channels() != channels {
            return Err(shape_err(what, channels, self.channels()));
        }
        Ok(())
    }

    /// Standardized copy of `maps`.
    pub fn apply(&self, maps: &FeatureMaps) -> Result<FeatureMaps> {
        let mut out = maps.clone();
        self.apply_in_place(&mut out)?;
        Ok(out)
    }

    /// Standardize `maps` in place (allocation-free).
    pub fn apply_in_place(&self, maps: &mut FeatureMaps) -> Result<()> {
        maps.check()?;
        if self.std.len() != self.mean.len() {
            return Err(shape_err(
                "standardizer std length (= mean length)",
                self.mean.len(),
                self.std.len(),
            ));
        }
        if maps.channels != self.channels() {
            return Err(shape_err(
                "feature channels for the standardizer",
                self.channels(),
                maps.channels,
            ));
        }
        for c in 0..maps.channels {
            let (m, inv) = (self.mean[c], 1.0 / self.std[c]);
            for v in maps.channel_mut(c) {
                *v = (*v - m) * inv;
            }
        }
        Ok(())
    }
}

/// Check that `sizes` (H, W) per level, finest first, form a pyramid: at least one level,
/// sizes positive, each level exactly half the height and width of the one before.
/// `what` names the thing in the error (e.g. "model file levels").
pub fn check_pyramid_sizes(what: &str, sizes: &[(usize, usize)]) -> Result<()> {
    if sizes.is_empty() {
        return Err(invalid(what, "needs at least one level"));
    }
    check_halving(what, sizes.iter().copied())
}

/// [`check_pyramid_sizes`] over an iterator (allocation-free when the sizes are valid).
pub(crate) fn check_halving(what: &str, sizes: impl Iterator<Item = (usize, usize)>) -> Result<()> {
    let mut prev: Option<(usize, usize)> = None;
    for (l, (h, w)) in sizes.enumerate() {
        if h == 0 || w == 0 {
            return Err(invalid(
                what,
                format!("level {l} is {h}x{w}: sizes must be positive"),
            ));
        }
        if let Some((ph, pw)) = prev {
            if h.checked_mul(2) != Some(ph) || w.checked_mul(2) != Some(pw) {
                return Err(invalid(
                    what,
                    format!(
                        "level {l} is {h}x{w}, but each level must be exactly half the one \
                         before (level {} is {ph}x{pw})",
                        l - 1
                    ),
                ));
            }
        }
        prev = Some((h, w));
    }
    Ok(())
}

/// The multiscale feature pyramid: level 0 is the standardized 32x32 map, level l + 1 a 2x2
/// mean pool of level l (SPEC section 2).
#[derive(Clone, Debug, PartialEq)]
pub struct FeaturePyramid {
    /// Levels, finest first; all have the same channel count.
    pub levels: Vec<FeatureMaps>,
}

impl FeaturePyramid {
    /// Build `n_levels` levels from already standardized maps. Height and width must be
    /// divisible by 2^(n_levels - 1).
    pub fn from_standardized(base: FeatureMaps, n_levels: usize) -> Result<Self> {
        base.check()?;
        if n_levels == 0 {
            return Err(invalid("pyramid", "needs at least one level"));
        }
        let div = 1usize << (n_levels - 1);
        if base.height % div != 0 || base.width % div != 0 {
            return Err(invalid(
                "pyramid",
                format!(
                    "{}x{} maps cannot be halved {} times",
                    base.height,
                    base.width,
                    n_levels - 1
                ),
            ));
        }
        let mut levels = Vec::with_capacity(n_levels);
        for l in 1..n_levels {
            let (c, h, w) = (base.channels, base.height >> l, base.width >> l);
            levels.push(FeatureMaps::zeros(c, h, w));
        }
        levels.insert(0, base);
        let mut p = Self { levels };
        p.pool_from_base();
        Ok(p)
    }

    /// Standardize raw maps with `std`, then build the pyramid.
    pub fn build(raw: &FeatureMaps, standardizer: &Standardizer, n_levels: usize) -> Result<Self> {
        Self::from_standardized(standardizer.apply(raw)?, n_levels)
    }

    /// Wrap given levels (checked: same channels, each level exactly half the size of the
    /// previous, see [`FeaturePyramid::check`]).
    pub fn from_levels(levels: Vec<FeatureMaps>) -> Result<Self> {
        let p = Self { levels };
        p.check()?;
        Ok(p)
    }

    /// Check the pyramid's geometry (allocation-free when it holds): at least one level, every
    /// level's maps consistent, one channel count, and each level exactly half the height and
    /// width of the one before (SPEC section 2: a 2x2 mean pool of the level below).
    pub fn check(&self) -> Result<()> {
        let Some(first) = self.levels.first() else {
            return Err(invalid("pyramid", "needs at least one level"));
        };
        let c = first.channels;
        for (l, m) in self.levels.iter().enumerate() {
            m.check()?;
            if m.channels != c {
                return Err(shape_err(
                    format!("pyramid level {l} channels"),
                    c,
                    m.channels,
                ));
            }
        }
        check_halving("pyramid", self.levels.iter().map(|m| (m.height, m.width)))
    }

    /// Overwrite this pyramid from new raw maps (same shapes), allocation-free: standardize into
    /// level 0, then pool.
    pub fn rebuild(&mut self, raw: &FeatureMaps, standardizer: &Standardizer) -> Result<()> {
        // The levels are public: check the geometry the pooling relies on.
        self.check()?;
        let (c, h, w) = self.levels[0].shape();
        raw.expect_shape("raw feature maps", c, h, w)?;
        self.levels[0].data.copy_from_slice(&raw.data);
        standardizer.apply_in_place(&mut self.levels[0])?;
        self.pool_from_base();
        Ok(())
    }

    /// Recompute levels 1.. from level 0.
    fn pool_from_base(&mut self) {
        for l in 1..self.levels.len() {
            let (lower, upper) = self.levels.split_at_mut(l);
            let src = &lower[l - 1];
            let dst = &mut upper[0];
            for c in 0..dst.channels {
                let s = src.channel(c);
                let sw = src.width;
                let dw = dst.width;
                for (y, row) in dst.channel_mut(c).chunks_exact_mut(dw).enumerate() {
                    for (x, v) in row.iter_mut().enumerate() {
                        let i = 2 * y * sw + 2 * x;
                        *v = 0.25 * (s[i] + s[i + 1] + s[i + sw] + s[i + sw + 1]);
                    }
                }
            }
        }
    }

    /// Number of channels C (0 for a pyramid without levels).
    pub fn channels(&self) -> usize {
        self.levels.first().map_or(0, |m| m.channels)
    }

    /// Number of levels L.
    pub fn n_levels(&self) -> usize {
        self.levels.len()
    }

    /// (H_l, W_l) of every level.
    pub fn level_sizes(&self) -> Vec<(usize, usize)> {
        self.levels.iter().map(|m| (m.height, m.width)).collect()
    }

    /// Total number of values, C * sum_l H_l W_l.
    pub fn len(&self) -> usize {
        self.levels.iter().map(|m| m.data.len()).sum()
    }

    /// True when there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Channel `c` of level `l`.
    pub fn map(&self, c: usize, l: usize) -> &[f32] {
        self.levels[l].channel(c)
    }

    /// Error unless `self` has `channels` channels and exactly these level sizes.
    pub fn expect_layout(
        &self,
        what: &str,
        channels: usize,
        sizes: &[(usize, usize)],
    ) -> Result<()> {
        let ok = self.levels.len() == sizes.len()
            && self.levels.iter().zip(sizes).all(|(m, &(h, w))| {
                m.channels == channels
                    && m.height == h
                    && m.width == w
                    && m.data.len() == channels * h * w
            });
        if !ok {
            return Err(shape_err(
                what,
                format!("{channels} channels, levels {sizes:?}"),
                format!(
                    "{} channels, levels {:?}",
                    self.levels.first().map_or(0, |m| m.channels),
                    self.level_sizes()
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn cl_index_is_level_major_and_invertible() {
        assert_eq!(cl_index(2, 0, 3), 2);
        assert_eq!(cl_index(0, 1, 3), 3);
        assert_eq!(cl_index(1, 2, 512), 1025);
        for k in 0..9 {
            let (c, l) = cl_of(k, 3);
            assert_eq!(cl_index(c, l, 3), k);
        }
    }

    #[test]
    fn pixel_features_and_byte_block_means_are_block_means() {
        let (w, h) = (128, 64);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let rgb: Vec<u8> = (0..w * h * 3).map(|_| rng.random()).collect();
        let f = pixel_features(&rgb, w, h).unwrap();
        assert_eq!(f.shape(), (3, 32, 32));
        // Independent computation of one block per channel: 4 x 2 pixels.
        for &(c, by, bx) in &[(0, 0, 0), (1, 5, 31), (2, 31, 7)] {
            let mut s = 0.0f64;
            for y in by * 2..by * 2 + 2 {
                for x in bx * 4..bx * 4 + 4 {
                    s += rgb[(y * w + x) * 3 + c] as f64;
                }
            }
            assert!((f.get(c, by, bx) as f64 - s / 8.0).abs() < 1e-4);
        }
        assert!(pixel_features(&rgb, 100, 64).is_err());
        assert!(pixel_features(&rgb[1..], w, h).is_err());

        // Byte block means round the same blocks half up: at 32 those of the pixel features
        // (sums of 8 pixels: exact in f32).
        let b = block_means_u8(&rgb, w, h, 32).unwrap();
        for (m, &v) in f.data.iter().zip(&b) {
            assert_eq!(v as f32, (m + 0.5).floor());
        }
        // At 16 each block sums four blocks of the pixel features (8 pixels each).
        let b = block_means_u8(&rgb, w, h, 16).unwrap();
        for (k, &v) in b.iter().enumerate() {
            let (c, by, bx) = (k / 256, k / 16 % 16, k % 16);
            let quad =
                [(0, 0), (0, 1), (1, 0), (1, 1)].map(|(dy, dx)| f.get(c, 2 * by + dy, 2 * bx + dx));
            let sum = quad.iter().map(|m| (m * 8.0) as u32).sum::<u32>();
            assert_eq!(v as u32, (sum + 16) / 32);
        }
        assert!(block_means_u8(&rgb, w, h, 0).is_err());
        assert!(block_means_u8(&rgb, w, h, 48).is_err());
        // Size 1 x 1 blocks are the image itself, channels first.
        let tiny: Vec<u8> = (0..2 * 2 * 3).map(|i| i as u8 * 20).collect();
        assert_eq!(
            block_means_u8(&tiny, 2, 2, 2).unwrap(),
            vec![0, 60, 120, 180, 20, 80, 140, 200, 40, 100, 160, 220]
        );
    }

    #[test]
    fn standardizer_gives_zero_mean_unit_std_and_guards_constants() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let maps: Vec<FeatureMaps> = (0..7)
            .map(|_| {
                let mut m = FeatureMaps::zeros(2, 4, 4);
                for (i, v) in m.data.iter_mut().enumerate() {
                    // channel 0 varies around 100 with std ~ 10; channel 1 is constant 3.
                    *v = if i < 16 {
                        100.0 + 10.0 * rng.random::<f32>()
                    } else {
                        3.0
                    };
                }
                m
            })
            .collect();
        let s = Standardizer::fit(&maps).unwrap();
        assert_eq!(s.std[1], 1.0);
        assert!((s.mean[1] - 3.0).abs() < 1e-6);
        let z: Vec<FeatureMaps> = maps.iter().map(|m| s.apply(m).unwrap()).collect();
        let vals: Vec<f64> = z
            .iter()
            .flat_map(|m| m.channel(0).iter().map(|&v| v as f64))
            .collect();
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64;
        assert!(mean.abs() < 1e-4, "mean {mean}");
        assert!((var - 1.0).abs() < 1e-4, "var {var}");
        assert!(z.iter().all(|m| m.channel(1).iter().all(|&v| v == 0.0)));
        assert!(Standardizer::fit(std::iter::empty::<FeatureMaps>()).is_err());
        let bad = FeatureMaps::zeros(3, 4, 4);
        assert!(s.apply(&bad).is_err());
    }

    #[test]
    fn from_levels_requires_each_level_exactly_half_the_previous() {
        let z = |c, h, w| FeatureMaps::zeros(c, h, w);
        assert!(FeaturePyramid::from_levels(vec![z(2, 8, 8), z(2, 4, 4), z(2, 2, 2)]).is_ok());
        assert!(FeaturePyramid::from_levels(vec![z(1, 3, 45)]).is_ok());
        for bad in [
            vec![z(2, 8, 8), z(2, 8, 8)],
            vec![z(2, 8, 8), z(2, 4, 3)],
            vec![z(2, 9, 9), z(2, 4, 4)],
            vec![z(2, 8, 8), z(2, 4, 4), z(2, 4, 4)],
            vec![z(2, 8, 8), z(3, 4, 4)],
            vec![],
        ] {
            let sizes: Vec<_> = bad.iter().map(|m| m.shape()).collect();
            assert!(FeaturePyramid::from_levels(bad).is_err(), "{sizes:?}");
        }
        assert!(check_pyramid_sizes("t", &[(32, 32), (16, 16), (8, 8)]).is_ok());
        assert!(check_pyramid_sizes("t", &[(32, 32), (32, 32)]).is_err());
        assert!(check_pyramid_sizes("t", &[(usize::MAX, 2), (usize::MAX / 2 + 1, 1)]).is_err());
        assert!(check_pyramid_sizes("t", &[]).is_err());
        // The levels are public: rebuilding a hand-made bad pyramid is an error, not a panic.
        let mut p = FeaturePyramid {
            levels: vec![z(1, 8, 8), z(1, 8, 8)],
        };
        assert!(p.rebuild(&z(1, 8, 8), &Standardizer::identity(1)).is_err());
        let mut empty = FeaturePyramid { levels: Vec::new() };
        assert!(empty
            .rebuild(&z(1, 8, 8), &Standardizer::identity(1))
            .is_err());
        assert_eq!(empty.channels(), 0);
        let short = Standardizer {
            mean: vec![0.0; 2],
            std: vec![1.0],
        };
        assert!(short.apply(&z(2, 4, 4)).is_err());
    }

    #[test]
    fn pyramid_levels_are_mean_pools() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let base =
            FeatureMaps::new(2, 8, 8, (0..128).map(|_| rng.random::<f32>()).collect()).unwrap();
        let p = FeaturePyramid::from_standardized(base.clone(), 3).unwrap();
        assert_eq!(p.level_sizes(), vec![(8, 8), (4, 4), (2, 2)]);
        // level 2 pixel (1, 0) of channel 1 is the mean of the 4x4 block rows 4..8, cols 0..4.
        let mut s = 0.0;
        for y in 4..8 {
            for x in 0..4 {
                s += base.get(1, y, x);
            }
        }
        assert!((p.levels[2].get(1, 1, 0) - s / 16.0).abs() < 1e-6);
        assert!(FeaturePyramid::from_standardized(FeatureMaps::zeros(1, 6, 6), 3).is_err());
        let mut q = p.clone();
        let raw = FeatureMaps::zeros(2, 8, 8);
        q.rebuild(&raw, &Standardizer::identity(2)).unwrap();
        assert!(q.levels.iter().all(|m| m.data.iter().all(|&v| v == 0.0)));
    }
}
