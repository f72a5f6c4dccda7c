//! Paper-style plots of a run (Figs. 4-8): linear and angular velocities,
//! position, Euler angles, ||e|| and cond(L), written as PNGs.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

use super::{SimError, SimRecord};

/// Fonts searched for the plot labels (Debian's fonts-dejavu-core first).
const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// plotters' ab_glyph backend draws no text until a font is registered; the
/// font is read once and kept for the life of the process.
fn ensure_font() -> Result<(), SimError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            for path in FONT_CANDIDATES {
                if let Ok(bytes) = std::fs::read(path) {
                    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                    if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                        return Ok(());
                    }
                }
            }
            Err(format!(
                "no usable font among {FONT_CANDIDATES:?} (install fonts-dejavu-core)"
            ))
        })
        .clone()
        .map_err(SimError::Plot)
}

/// One panel: several named series against time.
struct Panel<'a> {
    title: &'a str,
    y_label: &'a str,
    series: Vec<(&'a str, Vec<(f64, f64)>)>,
    log_y: bool,
}

const COLOURS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, plotters::coord::Shift>, panel: &Panel) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let points = panel
        .series
        .iter()
        .flat_map(|(_, s)| s.iter())
        .filter(|(_, y)| y.is_finite());
    let (mut t_max, mut y_min, mut y_max) = (1e-3_f64, f64::INFINITY, f64::NEG_INFINITY);
    for &(t, y) in points {
        t_max = t_max.max(t);
        if panel.log_y && y <= 0.0 {
            continue;
        }
        y_min = y_min.min(y);
        y_max = y_max.max(y);
    }
    if !y_min.is_finite() {
        (y_min, y_max) = if panel.log_y { (1e-4, 1.0) } else { (-1.0, 1.0) };
    }
    if (y_max - y_min).abs() < 1e-9 {
        y_min -= 0.5;
        y_max += 0.5;
    }
    let err = |e: plotters::drawing::DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(panel.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70);
    macro_rules! body {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc("time (s)")
                .y_desc(panel.y_label)
                .label_style(("sans-serif", 15))
                .draw()
                .map_err(err)?;
            for (i, (name, data)) in panel.series.iter().enumerate() {
                let colour = COLOURS[i % COLOURS.len()];
                let finite: Vec<(f64, f64)> = data
                    .iter()
                    .cloned()
                    .filter(|(_, y)| y.is_finite() && (!panel.log_y || *y > 0.0))
                    .collect();
                chart
                    .draw_series(LineSeries::new(finite, colour.stroke_width(2)))
                    .map_err(err)?
                    .label(*name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 15))
                .draw()
                .map_err(err)?;
        }};
    }
    if panel.log_y {
        let lo = (y_min * 0.5).max(1e-8);
        body!(builder
            .build_cartesian_2d(0.0..t_max, (lo..y_max * 2.0).log_scale())
            .map_err(err)?);
    } else {
        let pad = 0.08 * (y_max - y_min);
        body!(builder
            .build_cartesian_2d(0.0..t_max, (y_min - pad)..(y_max + pad))
            .map_err(err)?);
    }
    Ok(())
}

fn series(records: &[SimRecord], f: impl Fn(&SimRecord) -> f64) -> Vec<(f64, f64)> {
    records.iter().map(|r| (r.time, f(r))).collect()
}

fn panels(records: &[SimRecord]) -> Vec<(&'static str, Panel<'static>)> {
    vec![
        (
            "linear_velocity",
            Panel {
                title: "Commanded linear velocity (body)",
                y_label: "m/s",
                series: vec![
                    ("vx", series(records, |r| r.command[0])),
                    ("vy", series(records, |r| r.command[1])),
                    ("vz", series(records, |r| r.command[2])),
                ],
                log_y: false,
            },
        ),
        (
            "angular_velocity",
            Panel {
                title: "Commanded yaw rate (body)",
                y_label: "rad/s",
                series: vec![("wz", series(records, |r| r.command[3]))],
                log_y: false,
            },
        ),
        (
            "position",
            Panel {
                title: "Position (world)",
                y_label: "m",
                series: vec![
                    ("x", series(records, |r| r.position[0])),
                    ("y", series(records, |r| r.position[1])),
                    ("z", series(records, |r| r.position[2])),
                ],
                log_y: false,
            },
        ),
        (
            "euler_angles",
            Panel {
                title: "Euler angles",
                y_label: "deg",
                series: vec![
                    ("roll", series(records, |r| r.euler[0].to_degrees())),
                    ("pitch", series(records, |r| r.euler[1].to_degrees())),
                    ("yaw", series(records, |r| r.euler[2].to_degrees())),
                ],
                log_y: false,
            },
        ),
        (
            "error_norm",
            Panel {
                title: "Feature error norm ||e||",
                y_label: "||e|| (normalized)",
                series: vec![("||e||", series(records, |r| r.error_norm))],
                log_y: true,
            },
        ),
        (
            "condition_number",
            Panel {
                title: "Condition number of L",
                y_label: "cond(L)",
                series: vec![("cond(L)", series(records, |r| r.condition_number))],
                log_y: false,
            },
        ),
    ]
}

/// Writes one PNG per quantity plus `overview.png` with all six; returns the
/// paths written.
pub fn write_plots(records: &[SimRecord], out_dir: &Path, title: &str) -> Result<Vec<PathBuf>, SimError> {
    ensure_font()?;
    std::fs::create_dir_all(out_dir)?;
    let mut written = Vec::new();
    let all = panels(records);
    for (name, panel) in &all {
        let path = out_dir.join(format!("{name}.png"));
        {
            let root = BitMapBackend::new(&path, (900, 500)).into_drawing_area();
            root.fill(&WHITE).map_err(|e| SimError::Plot(e.to_string()))?;
            draw_panel(&root, panel).map_err(SimError::Plot)?;
            root.present().map_err(|e| SimError::Plot(e.to_string()))?;
        }
        written.push(path);
    }
    let path = out_dir.join("overview.png");
    {
        let root = BitMapBackend::new(&path, (1800, 1500)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| SimError::Plot(e.to_string()))?;
        let root = root
            .titled(title, ("sans-serif", 30))
            .map_err(|e| SimError::Plot(e.to_string()))?;
        let areas = root.split_evenly((3, 2));
        for (area, (_, panel)) in areas.iter().zip(all.iter()) {
            draw_panel(area, panel).map_err(SimError::Plot)?;
        }
        root.present().map_err(|e| SimError::Plot(e.to_string()))?;
    }
    written.push(path);
    Ok(written)
}
