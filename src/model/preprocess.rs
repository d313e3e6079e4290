//! Frame preprocessing (SPEC §1.1): decode JPEG/PNG → RGB, resize the short
//! side to `image_size` with bicubic filtering, center-crop, scale to [0, 1]
//! and normalise with the CLIP mean/std.
//!
//! The resize reproduces Pillow's `Image.resize(…, BICUBIC)` (the resampler
//! behind CLIP's and LAVIS' preprocessing) bit for bit: separable
//! convolution with a = −0.5, support widened by the downscale factor,
//! fixed-point coefficients with 22 fractional bits, horizontal pass first
//! with an 8-bit intermediate. The crop follows torchvision's `center_crop`.

use candle_core::{Device, Tensor};
use image::RgbImage;

use crate::config::VisionConfig;
use crate::error::{Error, Result};

/// Limits on accepted frames, checked before any pixel is decoded.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    pub min_side: u32,
    pub max_side: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            min_side: 8,
            max_side: 4096,
        }
    }
}

/// Decodes an encoded JPEG or PNG into RGB, rejecting sizes outside `limits`.
pub fn decode_image(bytes: &[u8], limits: ImageLimits) -> Result<RgbImage> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::Image(e.to_string()))?;
    match reader.format() {
        Some(image::ImageFormat::Jpeg) | Some(image::ImageFormat::Png) => {}
        Some(f) => {
            return Err(Error::Image(format!(
                "unsupported format {f:?}; send JPEG or PNG"
            )))
        }
        None => return Err(Error::Image("not a JPEG or PNG image".to_string())),
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| Error::Image(e.to_string()))?;
    if w < limits.min_side || h < limits.min_side || w > limits.max_side || h > limits.max_side {
        return Err(Error::ImageSize {
            width: w,
            height: h,
            min: limits.min_side,
            max: limits.max_side,
        });
    }
    if reader_is_jpeg(bytes) && !has_jpeg_end(bytes) {
        return Err(Error::Image(
            "truncated JPEG (no end-of-image marker)".to_string(),
        ));
    }
    let img = image::load_from_memory(bytes).map_err(|e| Error::Image(e.to_string()))?;
    Ok(img.to_rgb8())
}

fn reader_is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8])
}

/// A complete JPEG ends with the EOI marker (FF D9), possibly followed by padding.
/// Decoders fill a truncated scan with grey instead of failing, so check it here.
fn has_jpeg_end(bytes: &[u8]) -> bool {
    let tail = &bytes[bytes.len().saturating_sub(1024)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output pixel: first input index, number of taps, fixed-point weights.
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    weights: Vec<i32>,
}

fn precompute_coeffs(in_size: usize, out_size: usize) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut weights = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C `(int)` truncation toward zero, then clamping, as Pillow does.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..n {
            let v = if ww != 0.0 { k[x] / ww } else { k[x] };
            let f = v * (1u32 << PRECISION_BITS) as f64;
            weights[xx * ksize + x] = if v < 0.0 {
                (f - 0.5) as i32
            } else {
                (f + 0.5) as i32
            };
        }
        bounds.push((xmin, n));
    }
    Coeffs {
        ksize,
        bounds,
        weights,
    }
}

fn clip8(v: i32) -> u8 {
    if v >= (1 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// Pillow-exact bicubic resize of an RGB image.
pub fn resize_bicubic(img: &RgbImage, out_w: usize, out_h: usize) -> RgbImage {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let src = img.as_raw();
    let horiz = precompute_coeffs(in_w, out_w);
    let vert = precompute_coeffs(in_h, out_h);
    let need_h = out_w != in_w;
    let need_v = out_h != in_h;

    // Horizontal pass over only the rows the vertical pass reads.
    let (mut tmp, tmp_w, row0) = if need_h {
        let first = vert.bounds.first().map(|b| b.0).unwrap_or(0);
        let last = vert.bounds.last().map(|b| b.0 + b.1).unwrap_or(in_h);
        let rows = last - first;
        let mut out = vec![0u8; rows * out_w * 3];
        for y in 0..rows {
            let srow = &src[(y + first) * in_w * 3..(y + first + 1) * in_w * 3];
            for xx in 0..out_w {
                let (xmin, n) = horiz.bounds[xx];
                let k = &horiz.weights[xx * horiz.ksize..xx * horiz.ksize + n];
                let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                for (x, w) in k.iter().enumerate() {
                    let p = &srow[(x + xmin) * 3..(x + xmin) * 3 + 3];
                    for c in 0..3 {
                        acc[c] += p[c] as i32 * w;
                    }
                }
                for c in 0..3 {
                    out[(y * out_w + xx) * 3 + c] = clip8(acc[c]);
                }
            }
        }
        (out, out_w, first)
    } else {
        (src.to_vec(), in_w, 0)
    };

    if need_v {
        let mut out = vec![0u8; out_h * tmp_w * 3];
        for yy in 0..out_h {
            let (ymin, n) = vert.bounds[yy];
            let ymin = ymin - row0;
            let k = &vert.weights[yy * vert.ksize..yy * vert.ksize + n];
            for xx in 0..tmp_w {
                let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                for (y, w) in k.iter().enumerate() {
                    let p = &tmp[((y + ymin) * tmp_w + xx) * 3..((y + ymin) * tmp_w + xx) * 3 + 3];
                    for c in 0..3 {
                        acc[c] += p[c] as i32 * w;
                    }
                }
                for c in 0..3 {
                    out[(yy * tmp_w + xx) * 3 + c] = clip8(acc[c]);
                }
            }
        }
        tmp = out;
    }
    // Both dimensions are known, so the buffer always has the right length.
    RgbImage::from_raw(out_w as u32, out_h as u32, tmp)
        .unwrap_or_else(|| RgbImage::new(out_w as u32, out_h as u32))
}

/// Geometry of [`resize_center_crop`] for a `w`×`h` frame: the resized size
/// `(nw, nh)` and the crop's `(left, top)` in it.
pub fn crop_geometry(w: usize, h: usize, size: usize) -> (usize, usize, usize, usize) {
    let (nw, nh) = if w <= h {
        (size, ((size * h) as f64 / w.max(1) as f64) as usize)
    } else {
        (((size * w) as f64 / h.max(1) as f64) as usize, size)
    };
    let top = ((nh as f64 - size as f64) / 2.0).round_ties_even() as usize;
    let left = ((nw as f64 - size as f64) / 2.0).round_ties_even() as usize;
    (nw, nh, left, top)
}

/// Short side → `size` (long side truncated, as torchvision), then the central `size`² crop.
pub fn resize_center_crop(img: &RgbImage, size: usize) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (nw, nh, left, top) = crop_geometry(w, h, size);
    let resized = if (nw, nh) == (w, h) {
        img.clone()
    } else {
        resize_bicubic(img, nw, nh)
    };
    image::imageops::crop_imm(&resized, left as u32, top as u32, size as u32, size as u32)
        .to_image()
}

/// The vision tower's input transform, from decoded RGB to normalised CHW.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    image_size: usize,
    mean: [f32; 3],
    std: [f32; 3],
}

impl Preprocessor {
    pub fn new(cfg: &VisionConfig) -> Self {
        Self {
            image_size: cfg.image_size,
            mean: cfg.image_mean,
            std: cfg.image_std,
        }
    }

    /// RGB image of any size → pixel values `(3, S, S)` f32.
    pub fn forward(&self, img: &RgbImage, device: &Device) -> Result<Tensor> {
        self.normalise(&resize_center_crop(img, self.image_size), device)
    }

    /// An already cropped `S`×`S` image → pixel values `(3, S, S)` f32 (the
    /// second half of [`Preprocessor::forward`]; training caches crops).
    pub fn normalise(&self, crop: &RgbImage, device: &Device) -> Result<Tensor> {
        let s = self.image_size;
        let raw = crop.as_raw();
        if raw.len() != s * s * 3 {
            return Err(Error::Invalid(format!(
                "crop is {}x{}, the tower takes {s}x{s}",
                crop.width(),
                crop.height()
            )));
        }
        let mut chw = vec![0f32; 3 * s * s];
        for i in 0..s * s {
            for c in 0..3 {
                let v = raw[i * 3 + c] as f32 / 255.0;
                chw[c * s * s + i] = (v - self.mean[c]) / self.std[c];
            }
        }
        Ok(Tensor::from_vec(chw, (3, s, s), device)?)
    }
}
