//! Frame decoding against hostile input, library level: size, pixel and
//! aspect limits checked from the header; PNG colour types converted as
//! Pillow does; strict JPEG (declared size = coded size, no invalid markers,
//! no short scans); and the crop-before-resize path equal, bit for bit, to
//! resizing the whole frame and cropping (the previous implementation, kept
//! below as the reference).

use image::{DynamicImage, ImageBuffer, ImageEncoder, ImageFormat, Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use trackvla::model::preprocess::{
    crop_geometry, decode_image, resize_bicubic, resize_bicubic_window, resize_center_crop,
    ImageLimits,
};
use trackvla::Error;

/// The resize + crop as it was before crop-first: the whole frame resized,
/// then cropped. Verbatim apart from names.
mod reference {
    use image::RgbImage;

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
                        let p =
                            &tmp[((y + ymin) * tmp_w + xx) * 3..((y + ymin) * tmp_w + xx) * 3 + 3];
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

    /// Resize the whole frame, then crop (the previous `resize_center_crop`).
    pub fn resize_center_crop(img: &RgbImage, size: usize) -> RgbImage {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let (nw, nh, left, top) = trackvla::model::preprocess::crop_geometry(w, h, size);
        let resized = if (nw, nh) == (w, h) {
            img.clone()
        } else {
            resize_bicubic(img, nw, nh)
        };
        image::imageops::crop_imm(&resized, left as u32, top as u32, size as u32, size as u32)
            .to_image()
    }
}

fn noise(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let raw = (0..w * h * 3).map(|_| rng.random::<u8>()).collect();
    RgbImage::from_raw(w, h, raw).unwrap()
}

/// A camera-like frame: smooth gradients and edges, a little noise.
fn scene(w: u32, h: u32) -> RgbImage {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(u64::from(w * 31 + h));
    RgbImage::from_fn(w, h, |x, y| {
        let n: i32 = rng.random_range(-6..=6);
        let r = (x * 255 / w.max(1)) as i32 + n;
        let g = (y * 255 / h.max(1)) as i32 - n;
        let b = if (x / 40 + y / 30) % 2 == 0 { 200 } else { 40 } + n;
        Rgb([
            r.clamp(0, 255) as u8,
            g.clamp(0, 255) as u8,
            b.clamp(0, 255) as u8,
        ])
    })
}

fn jpeg(img: &DynamicImage, quality: u8) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(img)
        .unwrap();
    out
}

fn encode(img: &DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

/// What the decoder returned before strict checks and limits: the image
/// crate's lenient decode.
fn lenient(bytes: &[u8]) -> image::ImageResult<RgbImage> {
    image::load_from_memory(bytes).map(|i| i.to_rgb8())
}

fn is_image_err<T: std::fmt::Debug>(r: &trackvla::Result<T>) -> bool {
    matches!(r, Err(Error::Image(_)))
}

// ---------------------------------------------------------------- crop first

#[test]
fn crop_first_equals_resize_then_crop() {
    let sides = [8u32, 9, 223, 224, 225, 480, 640, 641, 1000];
    let mut shapes: Vec<(u32, u32)> = sides
        .iter()
        .flat_map(|&w| sides.iter().map(move |&h| (w, h)))
        .collect();
    shapes.extend([(1920, 1080), (1080, 1920), (1280, 720), (2000, 8)]);
    for (i, &(w, h)) in shapes.iter().enumerate() {
        let img = noise(w, h, i as u64);
        for size in [224, 37] {
            let new = resize_center_crop(&img, size);
            let old = reference::resize_center_crop(&img, size);
            assert_eq!(new.dimensions(), (size as u32, size as u32), "{w}x{h}");
            assert!(
                new == old,
                "{w}x{h} -> {size}: crop-first differs from resize+crop"
            );
        }
    }
}

#[test]
fn any_window_equals_that_part_of_the_full_resize() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for case in 0..300 {
        let (iw, ih) = (rng.random_range(1..70u32), rng.random_range(1..70u32));
        let (ow, oh) = (rng.random_range(1..90usize), rng.random_range(1..90usize));
        let img = noise(iw, ih, 1000 + case);
        let full = reference::resize_bicubic(&img, ow, oh);
        assert!(
            resize_bicubic(&img, ow, oh) == full,
            "{iw}x{ih} -> {ow}x{oh}"
        );
        let (l, t) = (rng.random_range(0..ow), rng.random_range(0..oh));
        let (cw, ch) = (rng.random_range(1..=ow - l), rng.random_range(1..=oh - t));
        let win = resize_bicubic_window(&img, ow, oh, l, t, cw, ch);
        let want =
            image::imageops::crop_imm(&full, l as u32, t as u32, cw as u32, ch as u32).to_image();
        assert!(
            win == want,
            "{iw}x{ih} -> {ow}x{oh}, window {cw}x{ch} at ({l},{t})"
        );
    }
}

#[test]
fn crop_geometry_is_unchanged() {
    assert_eq!(crop_geometry(640, 480, 224), (298, 224, 37, 0));
    assert_eq!(crop_geometry(480, 640, 224), (224, 298, 0, 37));
    assert_eq!(crop_geometry(224, 224, 224), (224, 224, 0, 0));
    assert_eq!(crop_geometry(1920, 1080, 224), (398, 224, 87, 0));
}

/// A 4096×1024 frame (at the aspect limit) costs a crop's worth of work, not
/// an 896×224 resize; 2000×8 (over the limit, but the function accepts it)
/// no longer resizes to 56000×224 first.
#[test]
fn crop_first_cost_does_not_grow_with_aspect() {
    let img = noise(2000, 8, 9);
    let t = std::time::Instant::now();
    let fast = resize_center_crop(&img, 224);
    let crop_first = t.elapsed();
    let t = std::time::Instant::now();
    let slow = reference::resize_center_crop(&img, 224);
    let full = t.elapsed();
    assert!(fast == slow);
    println!("2000x8 -> 224: crop-first {crop_first:?}, resize-then-crop {full:?}");
    assert!(
        crop_first * 5 < full,
        "crop-first {crop_first:?} should be far below resize-then-crop {full:?}"
    );
}

// ---------------------------------------------------------------- limits

#[test]
fn default_limits() {
    let l = ImageLimits::default();
    assert_eq!((l.min_side, l.max_side), (8, 4096));
    assert_eq!(l.max_pixels, 4_194_304);
    assert_eq!(l.max_aspect, 4.0);
}

#[test]
fn limits_name_what_was_exceeded() {
    let l = ImageLimits::default();
    for (w, h) in [
        (640, 480),
        (1920, 1080),
        (4096, 1024),
        (1024, 4096),
        (8, 32),
        (2048, 2048),
    ] {
        assert!(l.check(w, h).is_ok(), "{w}x{h}");
    }
    // Sides first: a 5000-px side is a size error even though it is a strip too.
    assert!(matches!(l.check(5000, 8), Err(Error::ImageSize { .. })));
    assert!(matches!(l.check(4, 4), Err(Error::ImageSize { .. })));
    let e = l.check(2049, 2048).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ImagePixels {
                max_pixels: 4_194_304,
                ..
            }
        ),
        "{e:?}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("2049x2048") && msg.contains("4194304"),
        "{msg}"
    );
    for (w, h) in [(4096, 8), (8, 4096), (4093, 1020), (33, 8)] {
        let e = l.check(w, h).unwrap_err();
        assert!(matches!(e, Error::ImageAspect { .. }), "{w}x{h}: {e:?}");
        assert!(e.to_string().contains(" 4 times"), "{e}");
    }
    let loose = ImageLimits {
        max_aspect: 600.0,
        max_pixels: u64::MAX,
        ..l
    };
    assert!(loose.check(4096, 8).is_ok());
    let nan = ImageLimits {
        max_aspect: f64::NAN,
        ..l
    };
    assert!(nan.check(640, 480).is_err(), "a NaN limit refuses");
}

#[test]
fn size_errors_map_to_400_with_their_codes() {
    use trackvla::server::ApiError;
    let l = ImageLimits::default();
    for (w, h, code) in [
        (5000, 8, "bad_image_size"),
        (4096, 4096, "image_too_many_pixels"),
        (4096, 8, "image_aspect"),
    ] {
        let e = ApiError::from(l.check(w, h).unwrap_err());
        assert_eq!((e.status.as_u16(), e.code), (400, code), "{w}x{h}");
    }
}

// ---------------------------------------------------------------- PNG

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 == 1 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// zlib stream of stored (uncompressed) blocks.
fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let mut out = vec![0x78, 0x01];
    let chunks: Vec<&[u8]> = data.chunks(65535).collect();
    for (i, c) in chunks.iter().enumerate() {
        out.push(u8::from(i + 1 == chunks.len()));
        out.extend((c.len() as u16).to_le_bytes());
        out.extend((!(c.len() as u16)).to_le_bytes());
        out.extend(*c);
    }
    if chunks.is_empty() {
        out.extend([1, 0, 0, 0xFF, 0xFF]);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in data {
        a = (a + u32::from(x)) % 65521;
        b = (b + a) % 65521;
    }
    out.extend(((b << 16) | a).to_be_bytes());
    out
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], body: &[u8]) {
    out.extend((body.len() as u32).to_be_bytes());
    let mut c = kind.to_vec();
    c.extend(body);
    out.extend(&c);
    out.extend(crc32(&c).to_be_bytes());
}

/// A PNG written by hand (any colour type and depth): `samples` row-major,
/// one value per channel, packed MSB first at `depth` bits.
#[allow(clippy::too_many_arguments)]
fn png(
    w: u32,
    h: u32,
    depth: u8,
    colour: u8,
    channels: usize,
    samples: &[u16],
    plte: Option<&[u8]>,
    trns: Option<&[u8]>,
) -> Vec<u8> {
    let mut raw = Vec::new();
    let per_row = w as usize * channels;
    for row in samples.chunks(per_row) {
        raw.push(0); // filter: none
        if depth == 16 {
            row.iter().for_each(|v| raw.extend(v.to_be_bytes()));
        } else {
            let mut byte = 0u8;
            let mut used = 0;
            for &v in row {
                byte |= (v as u8) << (8 - depth - used);
                used += depth;
                if used == 8 {
                    raw.push(byte);
                    (byte, used) = (0, 0);
                }
            }
            if used > 0 {
                raw.push(byte);
            }
        }
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([depth, colour, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    if let Some(p) = plte {
        chunk(&mut out, b"PLTE", p);
    }
    if let Some(t) = trns {
        chunk(&mut out, b"tRNS", t);
    }
    chunk(&mut out, b"IDAT", &zlib_stored(&raw));
    chunk(&mut out, b"IEND", &[]);
    out
}

#[test]
fn hand_written_png_is_valid() {
    // Guards the writer the colour tests rely on.
    let s: Vec<u16> = (0..8 * 8 * 3).map(|i| (i * 7 % 256) as u16).collect();
    let b = png(8, 8, 8, 2, 3, &s, None, None);
    let want: Vec<u8> = s.iter().map(|&v| v as u8).collect();
    assert_eq!(lenient(&b).unwrap().into_raw(), want);
}

#[test]
fn png_colour_types_convert_as_pillow() {
    let lim = ImageLimits::default();
    let (w, h) = (9u32, 8u32);
    let n = (w * h) as usize;
    let rgb = |v: Vec<[u8; 3]>| v.concat();
    // Grey at 1, 2, 4, 8 bits: scaled to 0..255 (Pillow's L;1/L;2/L;4 unpackers).
    for depth in [1u8, 2, 4, 8] {
        let max = (1u16 << depth) - 1;
        let s: Vec<u16> = (0..n).map(|i| (i as u16 * 5) % (max + 1)).collect();
        let got = decode_image(&png(w, h, depth, 0, 1, &s, None, None), lim).unwrap();
        let want = rgb(s
            .iter()
            .map(|&v| [(u32::from(v) * 255 / u32::from(max)) as u8; 3])
            .collect());
        assert_eq!(got.into_raw(), want, "grey {depth}-bit");
    }
    // Grey with a transparent value: transparency is ignored.
    let s: Vec<u16> = (0..n).map(|i| (i * 3 % 256) as u16).collect();
    let got = decode_image(&png(w, h, 8, 0, 1, &s, None, Some(&[0, 6])), lim).unwrap();
    assert_eq!(
        got.into_raw(),
        rgb(s.iter().map(|&v| [v as u8; 3]).collect())
    );
    // Grey + alpha, 8 and 16 bits: alpha dropped; 16-bit keeps the high byte.
    let s: Vec<u16> = (0..2 * n).map(|i| (i * 37 % 256) as u16).collect();
    let got = decode_image(&png(w, h, 8, 4, 2, &s, None, None), lim).unwrap();
    assert_eq!(
        got.into_raw(),
        rgb(s.chunks(2).map(|p| [p[0] as u8; 3]).collect())
    );
    let s: Vec<u16> = (0..2 * n)
        .map(|i| (i as u16).wrapping_mul(40_503))
        .collect();
    let got = decode_image(&png(w, h, 16, 4, 2, &s, None, None), lim).unwrap();
    assert_eq!(
        got.into_raw(),
        rgb(s.chunks(2).map(|p| [(p[0] >> 8) as u8; 3]).collect())
    );
    // 16-bit grey, RGB, RGBA: high byte, alpha dropped.
    let s: Vec<u16> = (0..n).map(|i| (i as u16).wrapping_mul(40_503)).collect();
    let got = decode_image(&png(w, h, 16, 0, 1, &s, None, None), lim).unwrap();
    assert_eq!(
        got.into_raw(),
        rgb(s.iter().map(|&v| [(v >> 8) as u8; 3]).collect())
    );
    let s: Vec<u16> = (0..3 * n)
        .map(|i| (i as u16).wrapping_mul(40_503))
        .collect();
    let got = decode_image(&png(w, h, 16, 2, 3, &s, None, None), lim).unwrap();
    assert_eq!(
        got.into_raw(),
        s.iter().map(|&v| (v >> 8) as u8).collect::<Vec<_>>()
    );
    let s: Vec<u16> = (0..4 * n)
        .map(|i| (i as u16).wrapping_mul(40_503))
        .collect();
    let got = decode_image(&png(w, h, 16, 6, 4, &s, None, None), lim).unwrap();
    let want: Vec<u8> = s
        .chunks(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .map(|v| (v >> 8) as u8)
        .collect();
    assert_eq!(got.into_raw(), want);
    // 8-bit RGBA: alpha dropped, colour not premultiplied.
    let s: Vec<u16> = (0..4 * n).map(|i| (i * 11 % 256) as u16).collect();
    let got = decode_image(&png(w, h, 8, 6, 4, &s, None, None), lim).unwrap();
    let want: Vec<u8> = s
        .chunks(4)
        .flat_map(|p| [p[0] as u8, p[1] as u8, p[2] as u8])
        .collect();
    assert_eq!(got.into_raw(), want);
    // Palette at 1, 2, 4, 8 bits, with and without tRNS: the palette colours.
    for depth in [1u8, 2, 4, 8] {
        let entries = 1usize << depth.min(5);
        let pal: Vec<u8> = (0..entries * 3).map(|i| (i * 53 % 256) as u8).collect();
        let s: Vec<u16> = (0..n).map(|i| (i * 7 % entries) as u16).collect();
        let want: Vec<u8> = s
            .iter()
            .flat_map(|&v| pal[v as usize * 3..v as usize * 3 + 3].to_vec())
            .collect();
        for trns in [None, Some(&[0u8, 128][..])] {
            let got = decode_image(&png(w, h, depth, 3, 1, &s, Some(&pal), trns), lim).unwrap();
            assert_eq!(got.into_raw(), want, "palette {depth}-bit, tRNS {trns:?}");
        }
    }
}

/// The 16-bit RGBA 4096×4096 PNG that used to cost ~180 MB and ~0.4 s per
/// frame is refused from its header: no pixel is inflated.
#[test]
fn huge_png_is_refused_before_decoding() {
    // The IDAT holds a single row: decoding would fail, so an error other
    // than ImagePixels would mean the decoder ran.
    let row: Vec<u16> = vec![1000; 4096 * 4];
    let mut b = png(4096, 1, 16, 6, 4, &row, None, None);
    b[16..24].copy_from_slice(&[0, 0, 16, 0, 0, 0, 16, 0]); // IHDR 4096x4096
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    let t = std::time::Instant::now();
    let r = decode_image(&b, ImageLimits::default());
    assert!(matches!(r, Err(Error::ImagePixels { .. })), "{r:?}");
    assert!(t.elapsed().as_millis() < 50, "{:?}", t.elapsed());
    let loose = ImageLimits {
        max_pixels: 1 << 24,
        ..ImageLimits::default()
    };
    assert!(
        is_image_err(&decode_image(&b, loose)),
        "short IDAT is a decode error"
    );
}

/// At the budget, the widest PNG (16-bit RGBA, 8 bytes a pixel) still fits
/// the decoder's allocation limit.
#[test]
fn png_16bit_rgba_at_the_pixel_budget_decodes() {
    let img = ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_fn(2048, 2048, |x, y| {
        image::Rgba([(x * 32) as u16, (y * 32) as u16, 0x1234, 0xFFFF])
    });
    let mut b = Vec::new();
    image::codecs::png::PngEncoder::new_with_quality(
        &mut b,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    )
    .write_image(
        bytemuck_u16(img.as_raw()).as_slice(),
        2048,
        2048,
        image::ExtendedColorType::Rgba16,
    )
    .unwrap();
    let got = decode_image(&b, ImageLimits::default()).unwrap();
    assert_eq!(got.dimensions(), (2048, 2048));
    assert_eq!(
        got.get_pixel(100, 7).0,
        [((100 * 32) >> 8) as u8, ((7 * 32) >> 8) as u8, 0x12]
    );
}

/// The encoder takes native-endian bytes of the samples.
fn bytemuck_u16(s: &[u16]) -> Vec<u8> {
    s.iter().flat_map(|v| v.to_ne_bytes()).collect()
}

#[test]
fn truncated_or_corrupt_png_is_bad_image() {
    let lim = ImageLimits::default();
    let b = encode(&DynamicImage::ImageRgb8(noise(64, 48, 5)), ImageFormat::Png);
    assert!(decode_image(&b, lim).is_ok());
    for cut in [b.len() / 2, b.len() - 13, 40] {
        assert!(is_image_err(&decode_image(&b[..cut], lim)), "cut at {cut}");
    }
    let mut bad = b.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x55; // inside IDAT: CRC mismatch
    assert!(is_image_err(&decode_image(&bad, lim)));
    assert!(is_image_err(&decode_image(&[], lim)));
    assert!(is_image_err(&decode_image(b"GIF89a....", lim)));
}

// ---------------------------------------------------------------- JPEG

/// Offsets in a JPEG: the frame header's marker and the first scan's
/// entropy-coded data (after its SOS segment).
fn layout(b: &[u8]) -> (usize, usize) {
    let (mut pos, mut sof) = (2, None);
    loop {
        assert_eq!(b[pos], 0xFF);
        let m = b[pos + 1];
        let len = usize::from(b[pos + 2]) << 8 | usize::from(b[pos + 3]);
        if (0xC0..=0xC2).contains(&m) {
            sof = Some(pos);
        }
        if m == 0xDA {
            return (sof.unwrap(), pos + 2 + len);
        }
        pos += 2 + len;
    }
}

fn with_size(b: &[u8], w: u16, h: u16) -> Vec<u8> {
    let (sof, _) = layout(b);
    let mut out = b.to_vec();
    out[sof + 5..sof + 7].copy_from_slice(&h.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&w.to_be_bytes());
    out
}

fn base_jpeg() -> Vec<u8> {
    jpeg(&DynamicImage::ImageRgb8(scene(640, 480)), 85)
}

#[test]
fn jpeg_declaring_more_pixels_than_its_scan_is_refused() {
    let b = base_jpeg();
    let lim = ImageLimits::default();
    assert!(decode_image(&b, lim).is_ok());
    // 4096x4096 over the 640x480 scan: over the budget by default; with the
    // budget raised, the short scan is caught before the decoder runs.
    let big = with_size(&b, 4096, 4096);
    assert!(matches!(
        decode_image(&big, lim),
        Err(Error::ImagePixels { .. })
    ));
    let loose = ImageLimits {
        max_pixels: 1 << 24,
        ..lim
    };
    let t = std::time::Instant::now();
    let r = decode_image(&big, loose);
    assert!(is_image_err(&r), "{r:?}");
    assert!(
        t.elapsed().as_millis() < 200,
        "refused in {:?}",
        t.elapsed()
    );
    // Within the budget: the lenient decoder accepts it and fills the rest.
    let mid = with_size(&b, 1280, 960);
    assert!(
        lenient(&mid).is_ok(),
        "the lenient decoder fills the missing blocks"
    );
    let r = decode_image(&mid, lim);
    let Err(Error::Image(msg)) = &r else {
        panic!("{r:?}")
    };
    assert!(msg.contains("ends before the blocks"), "{msg}");
    // Fewer pixels than the scan holds: data left over.
    let small = with_size(&b, 320, 240);
    let r = decode_image(&small, lim);
    let Err(Error::Image(msg)) = &r else {
        panic!("{r:?}")
    };
    assert!(msg.contains("beyond the blocks"), "{msg}");
}

#[test]
fn jpeg_with_invalid_markers_in_its_scan_is_refused() {
    let b = base_jpeg();
    assert!(decode_image(&b, ImageLimits::default()).is_ok());
    let (_, scan) = layout(&b);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    // ~2 KB of garbage whose FF bytes are followed by bytes that are neither
    // stuffing, RSTn nor a marker allowed there.
    let mut junk: Vec<u8> = (0..2048).map(|_| rng.random()).collect();
    for i in (0..junk.len() - 1).step_by(97) {
        junk[i] = 0xFF;
        junk[i + 1] = [0x01, 0x5A, 0xC0, 0xD8, 0x9C][i % 5];
    }
    let at = scan + (b.len() - scan) / 2;
    let mut bad = b[..at].to_vec();
    bad.extend(&junk);
    bad.extend(&b[at..]);
    let r = decode_image(&bad, ImageLimits::default());
    assert!(is_image_err(&r), "{r:?}");
    // One invalid marker, file size unchanged.
    for code in [0x01u8, 0x5A, 0xC4, 0xD3, 0xD8] {
        let mut bad = b.clone();
        let i = (at..b.len())
            .find(|&i| b[i] != 0xFF && b[i + 1] != 0xFF)
            .unwrap();
        bad[i] = 0xFF;
        bad[i + 1] = code;
        let r = decode_image(&bad, ImageLimits::default());
        assert!(is_image_err(&r), "FF {code:02X}: {r:?}");
    }
}

#[test]
fn truncated_jpeg_is_refused_even_with_an_end_marker() {
    let b = base_jpeg();
    let lim = ImageLimits::default();
    assert!(decode_image(&b, lim).is_ok());
    let mut cut = b[..b.len() / 3].to_vec();
    assert!(is_image_err(&decode_image(&cut, lim)), "no EOI");
    cut.extend([0xFF, 0xD9]);
    assert!(
        lenient(&cut).is_ok(),
        "the lenient decoder fills the missing scan"
    );
    let r = decode_image(&cut, lim);
    let Err(Error::Image(msg)) = &r else {
        panic!("{r:?}")
    };
    assert!(msg.contains("short scan"), "{msg}");
    // Cut anywhere in the scan, with EOI appended: always refused.
    let (_, scan) = layout(&b);
    for k in 1..20 {
        let mut cut = b[..scan + (b.len() - scan) * k / 20].to_vec();
        if cut.last() == Some(&0xFF) {
            cut.pop();
        }
        cut.extend([0xFF, 0xD9]);
        assert!(is_image_err(&decode_image(&cut, lim)), "cut at {k}/20");
    }
    // Header only, SOI only.
    assert!(is_image_err(&decode_image(&b[..scan], lim)));
    assert!(is_image_err(&decode_image(&[0xFF, 0xD8, 0xFF], lim)));
}

#[test]
fn unsupported_jpeg_processes_are_refused() {
    let b = base_jpeg();
    assert!(decode_image(&b, ImageLimits::default()).is_ok());
    let (sof, _) = layout(&b);
    for m in [0xC3u8, 0xC9, 0xCA, 0xC5] {
        let mut bad = b.clone();
        bad[sof + 1] = m;
        let r = decode_image(&bad, ImageLimits::default());
        assert!(is_image_err(&r), "SOF FF {m:02X}: {r:?}");
    }
}

/// Ordinary JPEGs decode to exactly the pixels the lenient decoder gives.
#[test]
fn ordinary_jpegs_decode_as_before() {
    let lim = ImageLimits::default();
    let mut files: Vec<(String, Vec<u8>)> = Vec::new();
    for (w, h) in [
        (640, 480),
        (8, 8),
        (9, 13),
        (223, 225),
        (1920, 1080),
        (480, 640),
    ] {
        let img = DynamicImage::ImageRgb8(scene(w, h));
        for q in [1u8, 10, 50, 75, 90, 100] {
            files.push((format!("{w}x{h} q{q}"), jpeg(&img, q)));
        }
        let grey = DynamicImage::ImageLuma8(img.to_luma8());
        files.push((format!("{w}x{h} grey"), jpeg(&grey, 80)));
        let noisy = DynamicImage::ImageRgb8(noise(w, h, 77));
        files.push((format!("{w}x{h} noise"), jpeg(&noisy, 95)));
    }
    // libjpeg-turbo's cjpeg: progressive, restart intervals, subsampling,
    // optimised tables, odd sizes (tests/fixtures/jpeg), and every other
    // JPEG in the repository.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut stack = vec![root.join("tests/fixtures"), root.join("weights")];
    let mut found = 0;
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                if !p.ends_with("refused") {
                    stack.push(p);
                }
            } else if p
                .extension()
                .is_some_and(|x| x.eq_ignore_ascii_case("jpg") || x.eq_ignore_ascii_case("jpeg"))
            {
                found += 1;
                files.push((p.display().to_string(), std::fs::read(&p).unwrap()));
            }
        }
    }
    assert!(found >= 8, "fixtures found: {found}");
    for (name, b) in &files {
        let want = lenient(b).unwrap();
        let got = decode_image(b, lim).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(got == want, "{name}: pixels differ");
    }
}

/// Bytes after the end-of-image marker (camera trailers) are ignored.
#[test]
fn bytes_after_jpeg_end_are_ignored() {
    let mut b = base_jpeg();
    let want = decode_image(&b, ImageLimits::default()).unwrap();
    b.extend(std::iter::repeat_n(0xAB, 3000));
    assert!(decode_image(&b, ImageLimits::default()).unwrap() == want);
}

/// The cjpeg fixtures (progressive, restarts, subsampling) are checked as
/// strictly: cut anywhere with EOI appended, or with a restart marker
/// renumbered, each is refused.
#[test]
fn cut_progressive_and_restart_jpegs_are_refused() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg");
    let lim = ImageLimits::default();
    let mut restarts = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let b = std::fs::read(&p).unwrap();
        let name = p.display();
        assert!(decode_image(&b, lim).is_ok(), "{name}");
        let (_, scan) = layout(&b);
        for k in 1..10 {
            let mut cut = b[..scan + (b.len() - 2 - scan) * k / 10].to_vec();
            while cut.last() == Some(&0xFF) {
                cut.pop();
            }
            cut.extend([0xFF, 0xD9]);
            assert!(
                is_image_err(&decode_image(&cut, lim)),
                "{name} cut at {k}/10"
            );
        }
        if let Some(i) = (scan..b.len() - 1).find(|&i| b[i] == 0xFF && b[i + 1] == 0xD1) {
            restarts += 1;
            let mut bad = b.clone();
            bad[i + 1] = 0xD2;
            assert!(
                is_image_err(&decode_image(&bad, lim)),
                "{name}: RST out of order"
            );
        }
    }
    assert!(restarts >= 3, "fixtures with restart markers: {restarts}");
}

/// 65 scans (jpegtran with a scan script: DC in two, then each AC
/// coefficient alone) are one more than the limit, though libjpeg decodes it.
#[test]
fn jpeg_with_too_many_scans_is_refused() {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/refused/65_scans.jpg");
    let b = std::fs::read(p).unwrap();
    assert!(lenient(&b).is_ok());
    let r = decode_image(&b, ImageLimits::default());
    let Err(Error::Image(msg)) = &r else {
        panic!("{r:?}")
    };
    assert!(msg.contains("more than 64 scans"), "{msg}");
}
