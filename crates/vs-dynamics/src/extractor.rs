//! The feature seam (CONVENTIONS, "Features are one seam"): y = h(x) for a batch of images.
//!
//! Every extractor — pixels here, the torch sidecar and the native ONNX runtime in
//! `vs-features`, a Python callable in the bindings — implements [`FeatureExtractor`]. Data
//! generation, training, FQI, evaluation and the onboard loop know only this trait, so adding
//! an extractor touches one place.
//!
//! Contract: images are row-major interleaved RGB (`height` x `width` x 3 bytes); the output
//! is one raw (unstandardized) [`FeatureMaps`] per image, C x 32 x 32 for a 128 x 128 image
//! (SPEC section 2), in input order. Standardization and the pyramid happen downstream.

use crate::error::{invalid, shape_err, Result};
use crate::features::{pixel_features_into, FeatureMaps, FEATURE_SIZE};

/// A feature extractor h(x): a batch of RGB images in, raw feature maps out.
///
/// Extractors may hold a process, a thread pool or a GPU session, so methods take `&mut self`;
/// callers batch every frame of a step into one [`FeatureExtractor::extract`] call.
pub trait FeatureExtractor: Send {
    /// The name recorded in data sets and model files ("pixels", "efficientnet-lite0:block3").
    fn kind(&self) -> &str;

    /// Channels C of every map this extractor produces.
    fn channels(&self) -> usize;

    /// What identifies this extractor's parameters beyond its kind (e.g. a digest of its
    /// weights file), for content-addressed caches; empty when the kind says it all.
    fn fingerprint(&self) -> String {
        String::new()
    }

    /// (H, W) of the maps for images of `width` x `height`: (32, 32) for 128 x 128 inputs.
    fn map_size(&self, width: usize, height: usize) -> Result<(usize, usize)> {
        check_image_size(width, height)?;
        Ok((FEATURE_SIZE, FEATURE_SIZE))
    }

    /// Features of `images` into `out` (same length; each entry is reshaped as needed, so a
    /// caller that reuses `out` across calls allocates nothing after the first). The batch is
    /// checked here ([`check_batch`]) and an empty one returns at once, so that every
    /// extractor's [`FeatureExtractor::extract_frames`] sees a checked, non-empty batch.
    fn extract(
        &mut self,
        images: &[&[u8]],
        width: usize,
        height: usize,
        out: &mut [FeatureMaps],
    ) -> Result<()> {
        check_batch(images, width, height, out)?;
        if images.is_empty() {
            return Ok(());
        }
        self.extract_frames(
            Frames {
                images,
                width,
                height,
            },
            out,
        )
    }

    /// Features of a batch that [`FeatureExtractor::extract`] checked (non-empty, one output
    /// per frame) into `out`, each entry reshaped as needed.
    fn extract_frames(&mut self, frames: Frames<'_>, out: &mut [FeatureMaps]) -> Result<()>;

    /// Convenience: features of `images` as a new vector.
    fn extract_vec(
        &mut self,
        images: &[&[u8]],
        width: usize,
        height: usize,
    ) -> Result<Vec<FeatureMaps>> {
        let (h, w) = self.map_size(width, height)?;
        let mut out = vec![FeatureMaps::zeros(self.channels(), h, w); images.len()];
        self.extract(images, width, height, &mut out)?;
        Ok(out)
    }
}

impl<E: FeatureExtractor + ?Sized> FeatureExtractor for Box<E> {
    fn kind(&self) -> &str {
        (**self).kind()
    }
    fn channels(&self) -> usize {
        (**self).channels()
    }
    fn fingerprint(&self) -> String {
        (**self).fingerprint()
    }
    fn map_size(&self, width: usize, height: usize) -> Result<(usize, usize)> {
        (**self).map_size(width, height)
    }
    fn extract_frames(&mut self, frames: Frames<'_>, out: &mut [FeatureMaps]) -> Result<()> {
        (**self).extract_frames(frames, out)
    }
}

/// A batch of frames, checked by [`FeatureExtractor::extract`]: each of `images` row-major
/// interleaved RGB of `height` x `width` x 3 bytes.
#[derive(Clone, Copy, Debug)]
pub struct Frames<'a> {
    pub images: &'a [&'a [u8]],
    pub width: usize,
    pub height: usize,
}

/// Error unless `width` x `height` images give 32 x 32 maps by whole blocks.
pub fn check_image_size(width: usize, height: usize) -> Result<()> {
    if width == 0 || height == 0 || width % FEATURE_SIZE != 0 || height % FEATURE_SIZE != 0 {
        return Err(invalid(
            "image size",
            format!(
                "{width}x{height} must be a positive multiple of {FEATURE_SIZE} in each direction"
            ),
        ));
    }
    Ok(())
}

/// Check a batch before extraction: one output per image, every image `width*height*3` bytes.
pub fn check_batch(
    images: &[&[u8]],
    width: usize,
    height: usize,
    out: &[FeatureMaps],
) -> Result<()> {
    check_image_size(width, height)?;
    if images.len() != out.len() {
        return Err(shape_err(
            "feature outputs (one per image)",
            images.len(),
            out.len(),
        ));
    }
    if let Some((i, im)) = images
        .iter()
        .enumerate()
        .find(|(_, im)| im.len() != width * height * 3)
    {
        return Err(shape_err(
            format!("image #{i} of {width}x{height} RGB, bytes"),
            width * height * 3,
            im.len(),
        ));
    }
    Ok(())
}

/// Reshape `m` to C x H x W (reusing its buffer).
pub fn reshape(m: &mut FeatureMaps, channels: usize, height: usize, width: usize) {
    m.channels = channels;
    m.height = height;
    m.width = width;
    m.data.resize(channels * height * width, 0.0);
}

/// Pixel features (SPEC section 2): RGB block means to 32 x 32, raw 0..255 values, C = 3.
/// Frames of a batch are independent and run in parallel on rayon's pool with the `parallel`
/// feature (on by default), one after another on the calling thread without it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PixelFeatures;

/// The kind name of pixel features.
pub const PIXELS: &str = "pixels";

impl FeatureExtractor for PixelFeatures {
    fn kind(&self) -> &str {
        PIXELS
    }

    fn channels(&self) -> usize {
        3
    }

    fn extract_frames(&mut self, frames: Frames<'_>, out: &mut [FeatureMaps]) -> Result<()> {
        let (images, width, height) = (frames.images, frames.width, frames.height);
        let run = |(im, o): (&&[u8], &mut FeatureMaps)| {
            reshape(o, 3, FEATURE_SIZE, FEATURE_SIZE);
            pixel_features_into(im, width, height, o)
        };
        #[cfg(feature = "parallel")]
        {
            use rayon::prelude::*;
            images.par_iter().zip(out.par_iter_mut()).try_for_each(run)
        }
        #[cfg(not(feature = "parallel"))]
        images.iter().zip(out.iter_mut()).try_for_each(run)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::pixel_features;

    #[test]
    fn pixel_extractor_matches_pixel_features_and_checks_the_batch() {
        let (w, h) = (64, 32);
        let a: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let b: Vec<u8> = (0..w * h * 3).map(|i| (i * 13 % 239) as u8).collect();
        let mut ex = PixelFeatures;
        let mut out = vec![FeatureMaps::zeros(1, 1, 1); 2];
        ex.extract(&[&a, &b], w, h, &mut out).unwrap();
        assert_eq!(out[0], pixel_features(&a, w, h).unwrap());
        assert_eq!(out[1], pixel_features(&b, w, h).unwrap());
        assert_eq!(ex.extract_vec(&[&b], w, h).unwrap()[0], out[1]);
        // Wrong output count, wrong byte count, bad size: errors.
        assert!(ex.extract(&[&a], w, h, &mut out).is_err());
        assert!(ex.extract(&[&a, &b[1..]], w, h, &mut out).is_err());
        assert!(ex.extract(&[&a, &b], 48, 32, &mut out).is_err());
        let mut boxed: Box<dyn FeatureExtractor> = Box::new(PixelFeatures);
        assert_eq!(boxed.kind(), "pixels");
        assert_eq!(boxed.extract_vec(&[&a], w, h).unwrap()[0], out[0]);
    }
}
