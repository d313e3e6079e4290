//! Latency-over-time plot of a [`BenchReport`], with small bitmap digits for
//! the axis labels (no font dependency).

use image::{Rgb, RgbImage};

use super::BenchReport;

/// 3×5 bitmap digits (and `.`), one row per 3 bits, for axis labels.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        _ => return None,
    })
}

fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: Rgb<u8>) {
    for (n, ch) in s.chars().enumerate() {
        let Some(g) = glyph(ch) else { continue };
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            put(
                                img,
                                x + (n as i64 * 4 + col) * scale + dx,
                                y + row as i64 * scale + dy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Latency (ms, y) over time (s, x), one colour per session, with the
/// overall p50 (green) and p99 (red) as horizontal lines and labelled ticks.
pub fn plot_latency(rep: &BenchReport) -> RgbImage {
    let (w, h) = (900i64, 500i64);
    let (l, r, t, b) = (60i64, 20i64, 20i64, 40i64);
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    let tmax = rep
        .samples
        .iter()
        .map(|s| s.0)
        .fold(rep.duration_s, f64::max)
        .max(1e-3);
    let lmax = (rep.latency_ms.max * 1.1).max(1.0);
    let px = |ts: f64| l + ((ts / tmax) * (w - l - r) as f64) as i64;
    let py = |ms: f64| h - b - ((ms / lmax) * (h - t - b) as f64) as i64;
    let grey = Rgb([200, 200, 200]);
    let black = Rgb([0, 0, 0]);
    for i in 0..=5 {
        let ms = lmax * i as f64 / 5.0;
        let y = py(ms);
        for x in l..(w - r) {
            put(&mut img, x, y, grey);
        }
        text(&mut img, 4, y - 5, &format!("{ms:.0}"), 2, black);
        let ts = tmax * i as f64 / 5.0;
        let x = px(ts);
        for y in t..(h - b) {
            put(&mut img, x, y, grey);
        }
        text(&mut img, x - 8, h - b + 8, &format!("{ts:.1}"), 2, black);
    }
    for (ms, c) in [
        (rep.latency_ms.p50, Rgb([0, 160, 0])),
        (rep.latency_ms.p99, Rgb([220, 0, 0])),
    ] {
        let y = py(ms);
        for x in l..(w - r) {
            put(&mut img, x, y, c);
        }
    }
    for &(ts, ms, k) in &rep.samples {
        let hue = ((k as f32 * 0.618_034) % 1.0) * 360.0;
        let [cr, cg, cb] = crate::sim::world::hsv_to_rgb(hue, 0.8, 0.8);
        let c = Rgb([(cr * 255.0) as u8, (cg * 255.0) as u8, (cb * 255.0) as u8]);
        let (x, y) = (px(ts), py(ms));
        for dy in -1..=1 {
            for dx in -1..=1 {
                put(&mut img, x + dx, y + dy, c);
            }
        }
    }
    img
}
