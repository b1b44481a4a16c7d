//! Training curves: CSV and a PNG of four panels (reward; cost against the limit; lambda; SR and
//! CR); the learned predictor's curves; and a sweep's SR, ITR and NT against the cost limit. Drawn
//! with the font embedded from `sim/assets` so that no font needs to be installed.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

use crate::trainer::stats::CurveRow;

/// Failure to write a curve or plot file.
#[derive(Debug, thiserror::Error)]
#[error("plot {path}: {message}")]
pub struct PlotError {
    /// The file.
    pub path: String,
    /// What went wrong.
    pub message: String,
}

const FONT_FAMILY: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../../sim/assets/DejaVuSans.ttf");

/// The CSV columns, in order.
pub const CSV_HEADER: &str = "update,steps,wall_s,reward,cost,intrusion,cost_limit,lambda,sr,cr,tr,episodes,policy_loss,value_loss,cost_value_loss,grad_norm,approx_kl,imitation_loss,steps_per_s,sim_s,act_s,learn_s";

/// Writes `rows` as CSV to `path`.
pub fn write_csv(rows: &[CurveRow], path: &Path) -> Result<(), PlotError> {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in rows {
        s.push_str(&format!(
            "{},{},{:.1},{:.4},{:.4},{:.4},{},{:.5},{:.4},{:.4},{:.4},{},{:.5},{:.5},{:.5},{:.4},{:.5},{:.5},{:.1},{:.3},{:.3},{:.3}\n",
            r.update, r.steps, r.wall_s, r.reward, r.cost, r.intrusion, r.cost_limit, r.lambda,
            r.sr, r.cr, r.tr, r.episodes, r.policy_loss, r.value_loss, r.cost_value_loss,
            r.grad_norm, r.approx_kl, r.imitation_loss, r.steps_per_s, r.sim_s, r.act_s, r.learn_s
        ));
    }
    std::fs::write(path, s).map_err(|e| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// The reference's training curve, (env steps, mean training-episode reward), from its
/// `progress.csv` (columns `misc/total_timesteps` and `eprewmean`; shared/reference/curves).
pub fn read_reference_curve(path: &Path) -> Result<Vec<(f64, f64)>, PlotError> {
    let err = |m: String| PlotError {
        path: path.display().to_string(),
        message: m,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| err(format!("no column `{name}`")))
    };
    let (steps, reward) = (col("misc/total_timesteps")?, col("eprewmean")?);
    lines
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let f: Vec<&str> = l.split(',').collect();
            let num = |c: usize| f.get(c).and_then(|v| v.trim().parse::<f64>().ok());
            match (num(steps), num(reward)) {
                (Some(s), Some(r)) => Ok((s, r)),
                _ => Err(err(format!("line {}: not two numbers in `{l}`", i + 2))),
            }
        })
        .collect()
}

/// Environment steps at which [`reward_comparison`] sets a run's training reward beside the
/// reference's.
const COMPARED_STEPS: [f64; 7] = [0.25e6, 0.5e6, 1e6, 2e6, 5e6, 1e7, 2e7];
/// Updates of a run averaged around each compared step count.
const COMPARED_UPDATES: usize = 10;

/// A markdown table of the training reward at 0.25, 0.5, 1, 2, 5, 10 and 20 M environment steps,
/// as far as the run goes (within 1 %): the run's (the mean of the `COMPARED_UPDATES` updates nearest each step
/// count) and the reference's (its curve interpolated linearly there).
pub fn reward_comparison(rows: &[CurveRow], reference: &[(f64, f64)]) -> String {
    // A run of N M steps ends a fraction of an update short of them (whole updates).
    let last = rows.last().map_or(0.0, |r| r.steps as f64);
    let at: Vec<f64> = COMPARED_STEPS
        .into_iter()
        .filter(|&x| x <= 1.01 * last)
        .collect();
    let ours = |x: f64| {
        let mut near: Vec<&CurveRow> = rows.iter().collect();
        near.sort_by(|a, b| {
            (a.steps as f64 - x)
                .abs()
                .total_cmp(&(b.steps as f64 - x).abs())
        });
        let near = &near[..near.len().min(COMPARED_UPDATES)];
        near.iter().map(|r| r.reward).sum::<f64>() / near.len() as f64
    };
    let theirs = |x: f64| {
        let k = reference.partition_point(|p| p.0 < x);
        match (k.checked_sub(1).map(|i| reference[i]), reference.get(k)) {
            (Some(a), Some(b)) if b.0 > a.0 => Some(a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0)),
            (_, Some(b)) if b.0 == x => Some(b.1),
            _ => None,
        }
    };
    let cells = |f: &dyn Fn(f64) -> Option<f64>| -> String {
        at.iter()
            .map(|&x| f(x).map_or(" - |".to_owned(), |v| format!(" {v:+.1} |")))
            .collect()
    };
    let head: String = at.iter().map(|x| format!(" {} M |", x / 1e6)).collect();
    format!(
        "| training reward at |{head}\n|---|{}\n| reference (GST, std 1) |{}\n| this run |{}\n",
        "---|".repeat(at.len()),
        cells(&theirs),
        cells(&|x| Some(ours(x))),
    )
}

/// A line of a panel: its name, colour and points.
type Series<'a> = Vec<(&'a str, RGBColor, Vec<(f64, f64)>)>;

/// Draws the curves of `rows` against environment steps to a PNG at `path`, with the reference's
/// reward curve (`reference`, as far as `rows` go) beside ours.
pub fn write_png(
    rows: &[CurveRow],
    reference: &[(f64, f64)],
    path: &Path,
) -> Result<(), PlotError> {
    let x_max = rows.last().map_or(1.0, |r| r.steps as f64).max(1.0);
    let of = |f: fn(&CurveRow) -> f64| rows.iter().map(|r| (r.steps as f64, f(r))).collect();
    let reference: Vec<(f64, f64)> = reference
        .iter()
        .copied()
        .filter(|&(x, _)| x <= x_max)
        .collect();
    let specs: Vec<(&str, Series)> = vec![
        (
            "episode reward",
            vec![
                ("reward", BLUE, of(|r| r.reward)),
                ("reference (GST, std 1)", BLACK, reference),
            ],
        ),
        (
            "episode cost vs limit",
            vec![
                ("cost", RED, of(|r| r.cost)),
                ("limit", BLACK, of(|r| r.cost_limit)),
            ],
        ),
        ("lambda", vec![("lambda", MAGENTA, of(|r| r.lambda))]),
        (
            "success / collision rate",
            vec![("SR", GREEN, of(|r| r.sr)), ("CR", RED, of(|r| r.cr))],
        ),
    ];
    let x_axis = XAxis {
        desc: "environment steps",
        max: x_max,
        format: |x| format!("{:.2}M", x / 1e6),
        markers: false,
    };
    draw_panels(path, (2, 2), &x_axis, specs)
}

/// The learned predictor's curves against epochs (fractional within an epoch): the training
/// loss, and the validation ADE / FDE beside constant velocity's.
pub fn write_predictor_png(
    loss: &[(f64, f64)],
    val: &[(f64, f64, f64)],
    cv: (f64, f64),
    path: &Path,
) -> Result<(), PlotError> {
    let x_max = loss.last().map_or(1.0, |p| p.0).max(1.0);
    let flat = |v: f64| vec![(0.0, v), (x_max, v)];
    let specs: Vec<(&str, Series)> = vec![
        (
            "training loss (ADE, m)",
            vec![("loss", BLUE, loss.to_vec())],
        ),
        (
            "validation ADE / FDE (m)",
            vec![
                ("ADE", BLUE, val.iter().map(|p| (p.0, p.1)).collect()),
                ("FDE", RED, val.iter().map(|p| (p.0, p.2)).collect()),
                ("CV ADE", BLACK, flat(cv.0)),
                ("CV FDE", MAGENTA, flat(cv.1)),
            ],
        ),
    ];
    let x_axis = XAxis {
        desc: "epochs",
        max: x_max,
        format: |x| format!("{x:.1}"),
        markers: false,
    };
    draw_panels(path, (1, 2), &x_axis, specs)
}

/// The paper's aggressiveness plot: SR (%), ITR (%) and NT (s) in `scenario` against the cost
/// limit, one marked line per named series of `(limit, [SR, ITR, NT])` points.
pub fn write_cost_limit_png(
    scenario: &str,
    series: &[(&str, Vec<(f64, [f64; 3])>)],
    path: &Path,
) -> Result<(), PlotError> {
    let colours = [BLUE, RED, GREEN, MAGENTA, BLACK];
    let x_max = series
        .iter()
        .flat_map(|(_, points)| points.iter().map(|p| p.0))
        .fold(0.0, f64::max);
    let titles = [
        format!("SR (%), {scenario}"),
        format!("ITR (%), {scenario}"),
        format!("NT (s), {scenario}"),
    ];
    let specs: Vec<(&str, Series)> = titles
        .iter()
        .enumerate()
        .map(|(k, title)| {
            let lines = series
                .iter()
                .zip(colours.iter().cycle())
                .map(|((name, points), &colour)| {
                    (
                        *name,
                        colour,
                        points.iter().map(|p| (p.0, p.1[k])).collect(),
                    )
                })
                .collect();
            (title.as_str(), lines)
        })
        .collect();
    let x_axis = XAxis {
        desc: "cost limit",
        max: 1.1 * x_max.max(0.1),
        format: |x| format!("{x:.1}"),
        markers: true,
    };
    draw_panels(path, (1, 3), &x_axis, specs)
}

struct XAxis {
    desc: &'static str,
    max: f64,
    format: fn(&f64) -> String,
    /// Draw each point as a dot too (for lines of a few points).
    markers: bool,
}

/// One panel per spec on a `grid` of panels, each line with its legend.
fn draw_panels(
    path: &Path,
    grid: (usize, usize),
    x: &XAxis,
    specs: Vec<(&str, Series)>,
) -> Result<(), PlotError> {
    let err = |m: String| PlotError {
        path: path.display().to_string(),
        message: m,
    };
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    if !*REGISTERED
        .get_or_init(|| register_font(FONT_FAMILY, FontStyle::Normal, FONT_BYTES).is_ok())
    {
        return Err(err("the embedded font could not be parsed".into()));
    }
    let size = (600 * grid.1 as u32, 450 * grid.0 as u32);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let panels = root.split_evenly(grid);
    for (area, (title, series)) in panels.iter().zip(specs) {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &(_, v) in series.iter().flat_map(|(_, _, points)| points) {
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        if hi - lo < 1e-9 {
            hi = lo + 1.0;
        }
        let pad = 0.05 * (hi - lo);
        let mut chart = ChartBuilder::on(area)
            .caption(title, (FONT_FAMILY, 22))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..x.max, (lo - pad)..(hi + pad))
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(x.desc)
            .x_labels(6)
            .x_label_formatter(&x.format)
            .label_style((FONT_FAMILY, 14))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (name, color, points) in series.into_iter().filter(|(_, _, p)| !p.is_empty()) {
            if x.markers {
                chart
                    .draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))
                    .map_err(|e| err(e.to_string()))?;
            }
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        }
        chart
            .configure_series_labels()
            .label_font((FONT_FAMILY, 14))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_curve_is_read_by_column_name_and_bad_rows_are_named() {
        let dir = std::env::temp_dir().join(format!("sonic-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("progress.csv");
        std::fs::write(
            &good,
            "misc/nupdates,misc/total_timesteps,fps,eprewmean\n20,80640,184,-17.5\n40,157440,179,-13.75\n",
        )
        .unwrap();
        let curve = read_reference_curve(&good).unwrap();
        assert_eq!(curve, vec![(80640.0, -17.5), (157440.0, -13.75)]);
        let png = dir.join("curves.png");
        write_png(&[CurveRow::default()], &curve, &png).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 0);
        let png2 = dir.join("predictor.png");
        write_predictor_png(
            &[(0.5, 0.1), (1.0, 0.08)],
            &[(1.0, 0.06, 0.12)],
            (0.07, 0.14),
            &png2,
        )
        .unwrap();
        assert!(std::fs::metadata(&png2).unwrap().len() > 0);
        std::fs::write(&good, "misc/total_timesteps,eprewmean\n80640,oops\n").unwrap();
        let e = read_reference_curve(&good).unwrap_err().to_string();
        assert!(e.contains("line 2"), "{e}");
        std::fs::write(&good, "steps,reward\n1,2\n").unwrap();
        let e = read_reference_curve(&good).unwrap_err().to_string();
        assert!(e.contains("misc/total_timesteps"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_reward_comparison_averages_ten_updates_and_interpolates_the_reference() {
        // 300 updates of 4,096 steps (1.23 M), reward = update index.
        let rows: Vec<CurveRow> = (1..=300)
            .map(|u| CurveRow {
                update: u,
                steps: 4096 * u,
                reward: u as f64,
                ..CurveRow::default()
            })
            .collect();
        let reference = [(0.0, -20.0), (1e6, 0.0), (2e6, 10.0)];
        let table = reward_comparison(&rows, &reference);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(
            lines[0], "| training reward at | 0.25 M | 0.5 M | 1 M |",
            "{table}"
        );
        assert_eq!(lines[1], "|---|---|---|---|", "{table}");
        assert_eq!(
            lines[2], "| reference (GST, std 1) | -15.0 | -10.0 | +0.0 |",
            "{table}"
        );
        // 0.25 M lies between updates 61 and 62: the ten nearest are 57-66, mean 61.5.
        assert_eq!(
            lines[3], "| this run | +61.5 | +122.5 | +244.5 |",
            "{table}"
        );
    }
}
