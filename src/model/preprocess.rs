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

mod jpeg;

/// Limits on accepted frames, all checked from the header before any pixel
/// is decoded, so a frame's decoding time and memory are bounded by them.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    /// Shortest accepted side, px.
    pub min_side: u32,
    /// Longest accepted side, px.
    pub max_side: u32,
    /// Most pixels (width × height) per frame. Decoding needs a few bytes per
    /// pixel (up to 8 for 16-bit RGBA PNG), so this bounds a frame's memory.
    pub max_pixels: u64,
    /// Largest long side / short side ratio. Cameras are 4:3 or 16:9; a
    /// 4096×8 strip would only cost resampling time and hold no scene.
    pub max_aspect: f64,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            min_side: 8,
            max_side: 4096,
            max_pixels: 4 * 1024 * 1024,
            max_aspect: 4.0,
        }
    }
}

impl ImageLimits {
    /// Checks a `width`×`height` header against every limit: sides first
    /// ([`Error::ImageSize`]), then the pixel budget ([`Error::ImagePixels`]),
    /// then the aspect ratio ([`Error::ImageAspect`]).
    pub fn check(&self, width: u32, height: u32) -> Result<()> {
        let (w, h) = (width, height);
        if w < self.min_side || h < self.min_side || w > self.max_side || h > self.max_side {
            return Err(Error::ImageSize {
                width: w,
                height: h,
                min: self.min_side,
                max: self.max_side,
            });
        }
        if u64::from(w) * u64::from(h) > self.max_pixels {
            return Err(Error::ImagePixels {
                width: w,
                height: h,
                max_pixels: self.max_pixels,
            });
        }
        let (long, short) = (w.max(h), w.min(h));
        // A NaN limit compares as `None`: it refuses rather than accepts.
        let within = f64::from(long).partial_cmp(&(f64::from(short) * self.max_aspect));
        if !matches!(
            within,
            Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
        ) {
            return Err(Error::ImageAspect {
                width: w,
                height: h,
                max_aspect: self.max_aspect,
            });
        }
        Ok(())
    }
}

/// Decodes an encoded JPEG or PNG into 8-bit RGB, refusing frames outside
/// `limits` before decoding and malformed data while decoding.
///
/// - The header's size is checked with [`ImageLimits::check`] first; the
///   decoder then runs under the image crate's [`image::Limits`] for exactly
///   that size, so its allocations stay bounded by the pixel budget.
/// - JPEG is checked strictly before it is decoded (see [`jpeg`]): marker
///   structure, the entropy-coded data of every scan decoding to exactly the
///   blocks the frame header declares, and an EOI marker closing the image.
///   Bytes after EOI are ignored.
/// - PNG: grey, grey+alpha, palette (with or without transparency) and
///   low-bit-depth images are converted as Pillow's `.convert("RGB")` does
///   (alpha dropped, grey replicated, palette looked up). 16-bit samples keep
///   their high byte, which is what Pillow does for 16-bit RGB and RGBA (for
///   16-bit grey Pillow clips to 255 instead; the high byte is kept here too).
///   Truncated or corrupt data (bad CRC, short IDAT) is an error.
pub fn decode_image(bytes: &[u8], limits: ImageLimits) -> Result<RgbImage> {
    let format = match image::guess_format(bytes) {
        Ok(f @ (image::ImageFormat::Jpeg | image::ImageFormat::Png)) => f,
        Ok(f) => {
            return Err(Error::Image(format!(
                "unsupported format {f:?}; send JPEG or PNG"
            )))
        }
        Err(_) => return Err(Error::Image("not a JPEG or PNG image".to_string())),
    };
    let reader = |limits: image::Limits| {
        let mut r = image::ImageReader::with_format(std::io::Cursor::new(bytes), format);
        r.limits(limits);
        r
    };
    // The header alone: no pixel buffer yet, and sizes are judged by `check`.
    let header_limits = {
        let mut l = image::Limits::no_limits();
        l.max_alloc = Some(HEADER_ALLOC);
        l
    };
    let (w, h) = reader(header_limits)
        .into_dimensions()
        .map_err(|e| Error::Image(e.to_string()))?;
    limits.check(w, h)?;
    if format == image::ImageFormat::Jpeg {
        jpeg::check_structure(bytes, w, h).map_err(Error::Image)?;
    }
    let decode_limits = {
        let mut l = image::Limits::default();
        l.max_image_width = Some(w);
        l.max_image_height = Some(h);
        l.max_alloc = Some(u64::from(w) * u64::from(h) * MAX_BYTES_PER_PIXEL + HEADER_ALLOC);
        l
    };
    let img = reader(decode_limits)
        .decode()
        .map_err(|e| Error::Image(e.to_string()))?;
    Ok(to_rgb8(img))
}

/// Decoder allocations beyond the pixel buffer (PNG text chunks, row
/// buffers, zlib state), bytes.
const HEADER_ALLOC: u64 = 8 << 20;
/// The widest decoded pixel: 16-bit RGBA.
const MAX_BYTES_PER_PIXEL: u64 = 8;

/// 8-bit images as `DynamicImage::into_rgb8` (alpha dropped, grey
/// replicated, as Pillow's `.convert("RGB")`); 16-bit ones by their high byte.
fn to_rgb8(img: image::DynamicImage) -> RgbImage {
    use image::DynamicImage as D;
    let (w, h) = (img.width(), img.height());
    let hi = |v: u16| (v >> 8) as u8;
    let from = |raw: Vec<u8>| RgbImage::from_raw(w, h, raw).unwrap_or_else(|| RgbImage::new(w, h));
    match img {
        D::ImageRgb16(b) => from(b.as_raw().iter().map(|&v| hi(v)).collect()),
        D::ImageRgba16(b) => from(
            b.as_raw()
                .chunks_exact(4)
                .flat_map(|p| [hi(p[0]), hi(p[1]), hi(p[2])])
                .collect(),
        ),
        D::ImageLuma16(b) => from(b.as_raw().iter().flat_map(|&v| [hi(v); 3]).collect()),
        D::ImageLumaA16(b) => from(
            b.as_raw()
                .chunks_exact(2)
                .flat_map(|p| [hi(p[0]); 3])
                .collect(),
        ),
        other => other.into_rgb8(),
    }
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

/// Pillow's coefficients for outputs `first..first + count` of an
/// `in_size` → `out_size` resize. Output `j`'s taps depend only on `j`,
/// `in_size` and `out_size`, so any range equals that slice of the full set.
fn precompute_coeffs(in_size: usize, out_size: usize, first: usize, count: usize) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(count);
    let mut weights = vec![0i32; count * ksize];
    let mut k = vec![0f64; ksize];
    for (i, xx) in (first..first + count).enumerate() {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C `(int)` truncation toward zero, then clamping, as Pillow does.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin).min(ksize);
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..n {
            let v = if ww != 0.0 { k[x] / ww } else { k[x] };
            let f = v * (1u32 << PRECISION_BITS) as f64;
            weights[i * ksize + x] = if v < 0.0 {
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
    resize_bicubic_window(img, out_w, out_h, 0, 0, out_w, out_h)
}

/// The `win_w`×`win_h` window at (`left`, `top`) of
/// `resize_bicubic(img, out_w, out_h)`, bit for bit, computing only its pixels.
///
/// Pillow's two passes compute each output column (horizontal pass, into an
/// 8-bit intermediate) and each output row (vertical pass) independently, so
/// the horizontal pass runs only for the window's columns and only over the
/// input rows the window's output rows read, and the vertical pass only for
/// the window's rows. The work is O(window × filter support) whatever the
/// frame's aspect ratio. A window reaching past the output is clipped to it.
pub fn resize_bicubic_window(
    img: &RgbImage,
    out_w: usize,
    out_h: usize,
    left: usize,
    top: usize,
    win_w: usize,
    win_h: usize,
) -> RgbImage {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let (left, top) = (left.min(out_w), top.min(out_h));
    let (win_w, win_h) = (win_w.min(out_w - left), win_h.min(out_h - top));
    let src = img.as_raw();
    let need_h = out_w != in_w;
    let need_v = out_h != in_h;
    let vert = need_v.then(|| precompute_coeffs(in_h, out_h, top, win_h));

    // Input rows the vertical pass reads (the window's own rows without it).
    let (row0, row1) = match &vert {
        Some(v) => (
            v.bounds.iter().map(|b| b.0).min().unwrap_or(0),
            v.bounds.iter().map(|b| b.0 + b.1).max().unwrap_or(0),
        ),
        None => (top, top + win_h),
    };
    let rows = row1.saturating_sub(row0);
    let mut tmp = vec![0u8; rows * win_w * 3];
    if need_h {
        let horiz = precompute_coeffs(in_w, out_w, left, win_w);
        for y in 0..rows {
            let srow = &src[(y + row0) * in_w * 3..(y + row0 + 1) * in_w * 3];
            for j in 0..win_w {
                let (xmin, n) = horiz.bounds[j];
                let k = &horiz.weights[j * horiz.ksize..j * horiz.ksize + n];
                let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                for (x, w) in k.iter().enumerate() {
                    let p = &srow[(x + xmin) * 3..(x + xmin) * 3 + 3];
                    for c in 0..3 {
                        acc[c] += p[c] as i32 * w;
                    }
                }
                for c in 0..3 {
                    tmp[(y * win_w + j) * 3 + c] = clip8(acc[c]);
                }
            }
        }
    } else {
        for y in 0..rows {
            let s0 = ((y + row0) * in_w + left) * 3;
            tmp[y * win_w * 3..(y + 1) * win_w * 3].copy_from_slice(&src[s0..s0 + win_w * 3]);
        }
    }

    let out = match &vert {
        Some(vert) => {
            let mut out = vec![0u8; win_h * win_w * 3];
            for i in 0..win_h {
                let (ymin, n) = vert.bounds[i];
                let ymin = ymin - row0;
                let k = &vert.weights[i * vert.ksize..i * vert.ksize + n];
                for xx in 0..win_w {
                    let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                    for (y, w) in k.iter().enumerate() {
                        let p =
                            &tmp[((y + ymin) * win_w + xx) * 3..((y + ymin) * win_w + xx) * 3 + 3];
                        for c in 0..3 {
                            acc[c] += p[c] as i32 * w;
                        }
                    }
                    for c in 0..3 {
                        out[(i * win_w + xx) * 3 + c] = clip8(acc[c]);
                    }
                }
            }
            out
        }
        None => tmp,
    };
    // Both dimensions are known, so the buffer always has the right length.
    RgbImage::from_raw(win_w as u32, win_h as u32, out)
        .unwrap_or_else(|| RgbImage::new(win_w as u32, win_h as u32))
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
///
/// Equal to resizing the whole frame with [`resize_bicubic`] and cropping, but
/// only the crop's pixels are computed ([`resize_bicubic_window`]): a
/// 4096×1024 frame costs about what a 224×224 crop of it needs, not a
/// 896×224 resize.
pub fn resize_center_crop(img: &RgbImage, size: usize) -> RgbImage {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (nw, nh, left, top) = crop_geometry(w, h, size);
    resize_bicubic_window(img, nw, nh, left, top, size, size)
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
    ///
    /// A frame that is already the `S`×`S` crop (the server crops each frame
    /// as it decodes it) is normalised as it is: the crop of a crop is itself.
    pub fn forward(&self, img: &RgbImage, device: &Device) -> Result<Tensor> {
        let s = self.image_size as u32;
        if img.dimensions() == (s, s) {
            return self.normalise(img, device);
        }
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
