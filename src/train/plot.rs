//! Loss-curve PNGs: the ones a training run writes (`loss.png`,
//! `pretrain_loss.png`) and `trackvla plot`, which redraws one from logs.

use std::path::PathBuf;

use anyhow::Context;

/// Draws loss curves (log scale, one colour per series, each smoothed with a
/// running mean over 1 % of the run) as a PNG, with a light grey line at every
/// power of ten and a grey line at each step of `marks` (where joined logs meet).
fn plot_series(
    series: &[([u8; 3], Vec<f32>)],
    marks: &[usize],
    path: &std::path::Path,
) -> anyhow::Result<()> {
    let (w, h) = (800u32, 400u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    let (lmin, lmax) = series
        .iter()
        .flat_map(|s| s.1.iter())
        .filter(|v| **v > 0.0 && v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
            (a.min(v.log10()), b.max(v.log10()))
        });
    let len = series.iter().map(|s| s.1.len()).max().unwrap_or(0);
    if len == 0 || !lmin.is_finite() {
        img.save(path)?;
        return Ok(());
    }
    let n = len.max(2) as f32;
    let span = (lmax - lmin).max(1e-3);
    let y_of = |l: f32| (h as f32 - 10.0 - (l - lmin) / span * (h - 20) as f32) as i64;
    let x_of = |i: usize| (i as f32 / (n - 1.0) * (w - 20) as f32) as i64 + 10;
    for decade in (lmin.ceil() as i32)..=(lmax.floor() as i32) {
        let y = y_of(decade as f32);
        if (0..h as i64).contains(&y) {
            for x in 0..w {
                img.put_pixel(x, y as u32, image::Rgb([220, 220, 220]));
            }
        }
    }
    for &m in marks {
        let x = x_of(m);
        if (0..w as i64).contains(&x) {
            for y in (0..h).filter(|y| y % 6 < 3) {
                img.put_pixel(x as u32, y, image::Rgb([150, 150, 150]));
            }
        }
    }
    for (colour, vals) in series {
        let k = (vals.len() / 100).max(1);
        let mut prev: Option<(i64, i64)> = None;
        for i in (0..vals.len()).step_by(k) {
            let chunk = &vals[i..(i + k).min(vals.len())];
            let v = chunk.iter().sum::<f32>() / chunk.len() as f32;
            if v <= 0.0 || !v.is_finite() {
                continue;
            }
            let (x, y) = (x_of(i), y_of(v.log10()));
            if let Some((px, py)) = prev {
                let steps = (x - px).abs().max((y - py).abs()).max(1);
                for s in 0..=steps {
                    let xx = px + (x - px) * s / steps;
                    let yy = py + (y - py) * s / steps;
                    if xx >= 0 && yy >= 0 && (xx as u32) < w && (yy as u32) < h {
                        img.put_pixel(xx as u32, yy as u32, image::Rgb(*colour));
                    }
                }
            }
            prev = Some((x, y));
        }
    }
    img.save(path)?;
    Ok(())
}

/// Colours of the first to fourth curve of a plot: black, red, blue, green.
const CURVE_COLOURS: [[u8; 3]; 4] = [[0, 0, 0], [200, 30, 30], [30, 30, 200], [30, 150, 30]];

/// Plots four series of a log, taken from each row by `f`, in
/// [`CURVE_COLOURS`].
pub(crate) fn plot_rows<R>(
    rows: &[R],
    f: [fn(&R) -> f32; 4],
    path: &std::path::Path,
) -> anyhow::Result<()> {
    let series: Vec<([u8; 3], Vec<f32>)> = CURVE_COLOURS
        .iter()
        .zip(f)
        .map(|(c, f)| (*c, rows.iter().map(f).collect()))
        .collect();
    plot_series(&series, &[], path)
}

/// Draws `pretrain_loss.png` in `dir`: total, cover, colour, frame.
pub(crate) fn plot_pretrain(
    rows: &[crate::train::pretrain::PretrainRow],
    dir: &std::path::Path,
) -> anyhow::Result<()> {
    plot_rows(
        rows,
        [|r| r.loss, |r| r.cover, |r| r.colour, |r| r.frame],
        &dir.join("pretrain_loss.png"),
    )
}

/// Flags of `trackvla plot`.
#[derive(clap::Args, Debug, Clone)]
pub struct PlotArgs {
    /// JSON-lines logs (`train_log.jsonl`, `pretrain_log.jsonl`), joined end
    /// to end in this order (a run continued with `--init` after another).
    #[arg(required = true)]
    pub logs: Vec<PathBuf>,
    /// Up to four numeric fields of each row, drawn black, red, blue, green.
    #[arg(long, value_delimiter = ',', default_values_t = ["loss".to_string(), "mse".to_string(), "bce".to_string(), "text".to_string()])]
    pub fields: Vec<String>,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

/// Redraws a loss-curve PNG (as `loss.png`; dashed lines where logs meet) from logs, e.g. for a chain of
/// runs or one stopped before it wrote its own.
pub fn plot_main(a: PlotArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        !a.fields.is_empty() && a.fields.len() <= CURVE_COLOURS.len(),
        "--fields takes one to four names, got {}",
        a.fields.len()
    );
    let mut series: Vec<([u8; 3], Vec<f32>)> = CURVE_COLOURS
        .iter()
        .zip(&a.fields)
        .map(|(c, _)| (*c, Vec::new()))
        .collect();
    let mut marks = Vec::new();
    for path in &a.logs {
        if !series[0].1.is_empty() {
            marks.push(series[0].1.len());
        }
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let row: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("{}:{}: not JSON", path.display(), i + 1))?;
            for (field, (_, vals)) in a.fields.iter().zip(series.iter_mut()) {
                let v = row
                    .get(field)
                    .and_then(serde_json::Value::as_f64)
                    .with_context(|| {
                        format!("{}:{}: no numeric field {field:?}", path.display(), i + 1)
                    })?;
                vals.push(v as f32);
            }
        }
    }
    plot_series(&series, &marks, &a.out)?;
    eprintln!(
        "{}: {} rows of {}",
        a.out.display(),
        series[0].1.len(),
        a.fields.join(", ")
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Joined logs make one PNG; a missing field or a non-JSON row is an
    /// error that names the file and line.
    #[test]
    fn plot_joins_logs_and_names_bad_rows() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.jsonl");
        let b = dir.path().join("b.jsonl");
        let rows = |k: f32| -> String {
            (0..30)
                .map(|i| format!("{{\"loss\":{},\"mse\":{}}}\n", k / (i + 1) as f32, 0.1))
                .collect()
        };
        std::fs::write(&a, rows(10.0)).unwrap();
        std::fs::write(&b, rows(1.0)).unwrap();
        let out = dir.path().join("p.png");
        let args = |logs: Vec<PathBuf>, fields: &[&str]| PlotArgs {
            logs,
            fields: fields.iter().map(|s| s.to_string()).collect(),
            out: out.clone(),
        };
        plot_main(args(vec![a.clone(), b.clone()], &["loss", "mse"])).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (800, 400));
        // The black loss curve and the grey seam where the logs meet are drawn.
        let black = img.pixels().filter(|p| p.0 == [0, 0, 0]).count();
        let seam = img.pixels().filter(|p| p.0 == [150, 150, 150]).count();
        assert!(black > 100 && seam > 100, "black {black}, seam {seam}");
        let e = plot_main(args(vec![a.clone()], &["loss", "bce"])).unwrap_err();
        assert!(
            e.to_string().contains("a.jsonl:1") && e.to_string().contains("bce"),
            "{e}"
        );
        std::fs::write(&b, "{\"loss\":1}\nnot json\n").unwrap();
        let e = plot_main(args(vec![b.clone()], &["loss"])).unwrap_err();
        assert!(e.to_string().contains("b.jsonl:2"), "{e}");
        assert!(plot_main(args(vec![a], &[])).is_err());
    }
}
