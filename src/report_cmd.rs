//! `magservo report CSV`: the paper-style figures of a run's CSV as PNG (plotters' bitmap
//! backend). The kind of CSV is read from its header:
//!
//! * `servo --task indent --out` (per tick): `indent_force.png` — 000 Fig.12, per frequency the
//!   desired and the applied magnetic force over the cycle phase θ = ωt and their difference —
//!   and `indent_gain.png` — 000 Fig.13, the estimated indentation gain over θ for 1, 10 and
//!   100 Hz beside the twin's true 000:(25);
//! * `servo --record DIR`'s `ticks.csv`: `positions.png` (measured minus set-point per axis
//!   over time, 001 Fig.8) and `currents.png` (the six coil currents);
//! * `servo --task great-circles|vortex|letters --out` (multicoil, per tick): `paths.png`
//!   (002 Fig. 6: preset and true paths of both robots in three projections), `errors.png`,
//!   `currents.png`;
//! * `servo --task grid|circles --out` (per window): `windows_std.png` (Brownian std per
//!   window for both allocations, 001 Fig.10/14) and `windows_current.png` (current norm,
//!   001 Fig.11).
//!
//! Text is drawn with the shipped DejaVu Sans Mono (`assets/fonts`), so no system font is
//! needed.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use plotters::prelude::*;

/// Options of `magservo report`.
#[derive(Debug, Clone, Args)]
pub struct ReportArgs {
    /// The CSV of a run: `servo --task indent --out`, a recording's `ticks.csv`, or
    /// `servo --task grid|circles --out`.
    pub csv: PathBuf,
    /// Folder for the PNG files. Default: the CSV's folder.
    #[arg(long, value_name = "DIR")]
    pub out_dir: Option<PathBuf>,
}

/// Columns that hold text (a phase name, an allocation method, a fault message); every other
/// column is numeric.
const TEXT_COLUMNS: [&str; 3] = ["phase", "method", "fault"];

/// A CSV read into named columns through the `csv` crate: numeric cells must be finite numbers
/// or empty (a value the run did not have: NaN, drawn as a gap); anything else is an error
/// naming the file, line and column. Text columns ([`TEXT_COLUMNS`]) are kept as text.
struct Table {
    names: Vec<String>,
    rows: usize,
    cols: HashMap<String, Vec<f64>>,
    text: HashMap<String, Vec<String>>,
}

impl Table {
    fn read(path: &Path) -> Result<Self> {
        let mut rdr = csv::ReaderBuilder::new()
            .flexible(true)
            .trim(csv::Trim::All)
            .from_path(path)
            .with_context(|| format!("reading {}", path.display()))?;
        let names: Vec<String> = rdr
            .headers()
            .with_context(|| format!("{}: header line", path.display()))?
            .iter()
            .map(str::to_owned)
            .collect();
        if names.iter().all(String::is_empty) {
            bail!("{}: empty file", path.display());
        }
        let mut cols: HashMap<String, Vec<f64>> = HashMap::new();
        let mut text: HashMap<String, Vec<String>> = HashMap::new();
        let mut cells_read = 0usize;
        let mut rows = 0usize;
        for rec in rdr.records() {
            let rec = rec.with_context(|| format!("reading {}", path.display()))?;
            let line = rec.position().map_or(0, csv::Position::line);
            if rec.iter().all(str::is_empty) {
                continue;
            }
            if rec.len() != names.len() {
                bail!(
                    "{} line {line}: {} fields, the header has {}",
                    path.display(),
                    rec.len(),
                    names.len()
                );
            }
            cells_read += rec.len();
            rows += 1;
            if cells_read > crate::csv_io::MAX_CELLS {
                bail!(
                    "{}: more than {} cells",
                    path.display(),
                    crate::csv_io::MAX_CELLS
                );
            }
            for (c, (name, cell)) in names.iter().zip(rec.iter()).enumerate() {
                if TEXT_COLUMNS.contains(&name.as_str()) {
                    text.entry(name.clone()).or_default().push(cell.to_string());
                    continue;
                }
                let v = if cell.is_empty() {
                    f64::NAN
                } else {
                    cell.parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .with_context(|| {
                            format!(
                                "{} line {line}, column {} ({name}): {cell:?} is not a finite \
                                 number",
                                path.display(),
                                c + 1
                            )
                        })?
                };
                cols.entry(name.clone()).or_default().push(v);
            }
        }
        Ok(Self {
            names,
            rows,
            cols,
            text,
        })
    }

    fn has(&self, names: &[&str]) -> bool {
        names.iter().all(|n| self.names.iter().any(|m| m == n))
    }

    fn col(&self, name: &str) -> &[f64] {
        self.cols.get(name).map_or(&[], |v| v.as_slice())
    }

    fn text(&self, name: &str) -> &[String] {
        self.text.get(name).map_or(&[], |v| v.as_slice())
    }
}

/// Read `path` as `report` does (the fuzz harness's entry): the number of rows, or the error.
#[doc(hidden)]
pub fn read_for_fuzzing(path: &Path) -> Result<usize> {
    Table::read(path).map(|t| t.rows)
}

/// DejaVu Sans Mono, shipped in `assets/fonts` (Bitstream Vera licence, beside it): the
/// figures need no system font and render the same on every machine.
static FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSansMono.ttf");

/// Register the shipped font as plotters' "sans-serif" (once per process).
fn register_font() -> Result<()> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    anyhow::ensure!(
        ok,
        "the shipped font assets/fonts/DejaVuSansMono.ttf did not load"
    );
    Ok(())
}

/// One line (or point cloud) of a panel.
struct Series<'a> {
    label: &'a str,
    x: Vec<f64>,
    y: Vec<f64>,
    color: RGBColor,
    points: bool,
}

/// A panel: title, axis labels, series.
struct Panel<'a> {
    title: String,
    x_label: &'a str,
    y_label: &'a str,
    series: Vec<Series<'a>>,
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 * hi.abs().max(1.0) {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Draw panels in a grid of `rows` × `cols` into `path` (PNG).
fn draw(path: &Path, size: (u32, u32), rows: usize, cols: usize, panels: &[Panel]) -> Result<()> {
    let err = |e: String| anyhow::anyhow!("drawing {}: {e}", path.display());
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let areas = root.split_evenly((rows, cols));
    for (area, p) in areas.iter().zip(panels) {
        let (x0, x1) = range(p.series.iter().flat_map(|s| s.x.iter().copied()));
        let (y0, y1) = range(p.series.iter().flat_map(|s| s.y.iter().copied()));
        let mut chart = ChartBuilder::on(area)
            .caption(&p.title, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(p.x_label)
            .y_desc(p.y_label)
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for s in &p.series {
            let pts: Vec<(f64, f64)> =
                s.x.iter()
                    .zip(&s.y)
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|(x, y)| (*x, *y))
                    .collect();
            let color = s.color;
            let drawn = if s.points {
                chart
                    .draw_series(
                        pts.iter()
                            .map(|&(x, y)| Circle::new((x, y), 1, color.filled())),
                    )
                    .map_err(|e| err(e.to_string()))?
            } else {
                chart
                    .draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(|e| err(e.to_string()))?
            };
            drawn.label(s.label).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
            });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

const RED: RGBColor = RGBColor(200, 30, 30);
const GREEN: RGBColor = RGBColor(20, 150, 60);
const BLUE_: RGBColor = RGBColor(30, 80, 200);
const GREY: RGBColor = RGBColor(120, 120, 120);
const AXES: [RGBColor; 6] = [
    RGBColor(200, 30, 30),
    RGBColor(20, 150, 60),
    RGBColor(30, 80, 200),
    RGBColor(220, 140, 0),
    RGBColor(140, 40, 160),
    RGBColor(0, 150, 170),
];

/// Nine coils' colours: the six axes' and three more.
const COIL_COLOURS: [RGBColor; 9] = [
    AXES[0],
    AXES[1],
    AXES[2],
    AXES[3],
    AXES[4],
    AXES[5],
    RGBColor(110, 70, 30),
    RGBColor(230, 90, 170),
    RGBColor(60, 60, 60),
];

fn indent(t: &Table, dir: &Path) -> Result<Vec<PathBuf>> {
    let freq = t.col("freq_hz");
    let phase = t.text("phase");
    let mut freqs: Vec<f64> = Vec::new();
    for &f in freq {
        if f.is_finite() && !freqs.contains(&f) {
            freqs.push(f);
        }
    }
    let pick = |f: f64, name: &str| -> Vec<f64> {
        t.col(name)
            .iter()
            .zip(freq)
            .zip(phase)
            .filter(|((_, &g), p)| g == f && p.as_str() == "indent")
            .map(|((v, _), _)| *v)
            .collect()
    };
    let gain_labels: Vec<String> = freqs.iter().map(|f| format!("{f} Hz a_hat")).collect();
    let true_label = freqs
        .first()
        .map(|f| format!("true a_z ({f} Hz)"))
        .unwrap_or_default();
    let gain_colors = [RED, GREEN, BLUE_];
    let mut panels = Vec::new();
    let mut gain_series = Vec::new();
    for (i, &f) in freqs.iter().enumerate() {
        let wrapped: Vec<f64> = pick(f, "theta_rad")
            .iter()
            .map(|t| t.rem_euclid(2.0 * std::f64::consts::PI))
            .collect();
        gain_series.push(Series {
            label: &gain_labels[i],
            x: wrapped.clone(),
            y: pick(f, "a_hat_m_per_n"),
            color: gain_colors[i % 3],
            points: true,
        });
        if i == 0 {
            gain_series.push(Series {
                label: &true_label,
                x: wrapped.clone(),
                y: pick(f, "a_true_m_per_n"),
                color: GREY,
                points: true,
            });
        }
        let f_id = pick(f, "f_id_pn");
        let f_m = pick(f, "f_m_pn");
        let err: Vec<f64> = f_m.iter().zip(&f_id).map(|(a, b)| a - b).collect();
        let n = err.len().max(1) as f64;
        let mean = err.iter().sum::<f64>() / n;
        let std = (err.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n).sqrt();
        panels.push(Panel {
            title: format!("{f} Hz: magnetic and desired force"),
            x_label: "theta = wt [rad]",
            y_label: "force [pN]",
            series: vec![
                Series {
                    label: "f_m (applied)",
                    x: wrapped.clone(),
                    y: f_m,
                    color: GREEN,
                    points: true,
                },
                Series {
                    label: "f_Id (desired)",
                    x: wrapped.clone(),
                    y: f_id,
                    color: RED,
                    points: true,
                },
            ],
        });
        panels.push(Panel {
            title: format!("{f} Hz: f_m - f_Id, mean {mean:.3} pN, std {std:.3} pN"),
            x_label: "theta = wt [rad]",
            y_label: "force error [pN]",
            series: vec![Series {
                label: "f_m - f_Id",
                x: wrapped,
                y: err,
                color: BLUE_,
                points: true,
            }],
        });
    }
    let force = dir.join("indent_force.png");
    draw(
        &force,
        (1400, 420 * freqs.len().max(1) as u32),
        freqs.len().max(1),
        2,
        &panels,
    )?;
    let gain = dir.join("indent_gain.png");
    draw(
        &gain,
        (1000, 600),
        1,
        1,
        &[Panel {
            title: "indentation gain estimate over the cycle (000 Fig.13)".into(),
            x_label: "theta = wt [rad]",
            y_label: "a_z [m/N]",
            series: gain_series,
        }],
    )?;
    Ok(vec![force, gain])
}

fn ticks(t: &Table, dir: &Path) -> Result<Vec<PathBuf>> {
    let time = t.col("t_s").to_vec();
    let mut panels = Vec::new();
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        let pos = t.col(&format!("pos_{axis}_um"));
        let set = t.col(&format!("setpoint_{axis}_um"));
        let err: Vec<f64> = pos.iter().zip(set).map(|(p, s)| (p - s) * 1e3).collect();
        panels.push(Panel {
            title: format!("{axis}: measured minus set-point"),
            x_label: "t [s]",
            y_label: "error [nm]",
            series: vec![Series {
                label: axis,
                x: time.clone(),
                y: err,
                color: AXES[k],
                points: false,
            }],
        });
    }
    let positions = dir.join("positions.png");
    draw(&positions, (1200, 1000), 3, 1, &panels)?;
    // Current drive records coil currents (i1_a..), flux drive desired Hall voltages (v1_v..).
    let (column, labels, title, y_label, file) = if t.has(&["i1_a"]) {
        (
            "i{}_a",
            ["I1", "I2", "I3", "I4", "I5", "I6"],
            "coil currents",
            "current [A]",
            "currents.png",
        )
    } else {
        (
            "v{}_v",
            ["V1", "V2", "V3", "V4", "V5", "V6"],
            "desired Hall voltages (flux drive)",
            "Hall voltage [V]",
            "hall_voltages.png",
        )
    };
    let series = (1..=6)
        .map(|i| Series {
            label: labels[i - 1],
            x: time.clone(),
            y: t.col(&column.replace("{}", &i.to_string())).to_vec(),
            color: AXES[i - 1],
            points: false,
        })
        .collect();
    let commands = dir.join(file);
    draw(
        &commands,
        (1200, 500),
        1,
        1,
        &[Panel {
            title: title.into(),
            x_label: "t [s]",
            y_label,
            series,
        }],
    )?;
    Ok(vec![positions, commands])
}

/// `servo --task great-circles|vortex|letters --out`: `paths.png` (002 Fig. 6: each robot's
/// preset path, grey dots, and its true path, in the three projections), `errors.png` (the
/// distance between them over time) and `currents.png` (every coil).
fn multicoil(t: &Table, dir: &Path) -> Result<Vec<PathBuf>> {
    const MM: f64 = 1e3;
    let time = t.col("t_s").to_vec();
    let robot_colour = [RED, BLUE_];
    let labels = [["path 1", "robot 1"], ["path 2", "robot 2"]];
    let axis_names = ["x", "y", "z"];
    let mut panels = Vec::new();
    for (a, b, title) in [
        (1, 2, "y-z (camera 1's view)"),
        (0, 2, "x-z (camera 2's view)"),
        (0, 1, "x-y (from above)"),
    ] {
        let mut series = Vec::new();
        for j in 0..2 {
            for (what, colour, points) in [("path", GREY, true), ("true", robot_colour[j], false)] {
                let col = |c: usize| {
                    t.col(&format!("r{}_{what}_{}_m", j + 1, axis_names[c]))
                        .iter()
                        .map(|v| v * MM)
                        .collect::<Vec<f64>>()
                };
                series.push(Series {
                    label: labels[j][usize::from(!points)],
                    x: col(a),
                    y: col(b),
                    color: colour,
                    points,
                });
            }
        }
        panels.push(Panel {
            title: title.into(),
            x_label: ["x [mm]", "y [mm]", "z [mm]"][a],
            y_label: ["x [mm]", "y [mm]", "z [mm]"][b],
            series,
        });
    }
    let paths = dir.join("paths.png");
    draw(&paths, (1500, 520), 1, 3, &panels)?;
    let err = |j: usize| -> Vec<f64> {
        let [tx, ty, tz, px, py, pz] = ["true_x", "true_y", "true_z", "path_x", "path_y", "path_z"]
            .map(|c| t.col(&format!("r{j}_{c}_m")));
        (0..t.rows)
            .map(|i| {
                let d = [tx[i] - px[i], ty[i] - py[i], tz[i] - pz[i]];
                d.iter().map(|v| v * v).sum::<f64>().sqrt() * 1e6
            })
            .collect()
    };
    let errors = dir.join("errors.png");
    draw(
        &errors,
        (1200, 500),
        1,
        1,
        &[Panel {
            title: "distance to the preset path".into(),
            x_label: "t [s]",
            y_label: "error [um]",
            series: (1..=2)
                .map(|j| Series {
                    label: ["robot 1", "robot 2"][j - 1],
                    x: time.clone(),
                    y: err(j),
                    color: robot_colour[j - 1],
                    points: false,
                })
                .collect(),
        }],
    )?;
    let n_coils = (1..).take_while(|k| t.has(&[&format!("i{k}_a")])).count();
    const COIL_LABELS: [&str; 12] = [
        "I1", "I2", "I3", "I4", "I5", "I6", "I7", "I8", "I9", "I10", "I11", "I12",
    ];
    let currents = dir.join("currents.png");
    draw(
        &currents,
        (1200, 500),
        1,
        1,
        &[Panel {
            title: "coil currents".into(),
            x_label: "t [s]",
            y_label: "current [A]",
            series: (1..=n_coils.min(12))
                .map(|k| Series {
                    label: COIL_LABELS[k - 1],
                    x: time.clone(),
                    y: t.col(&format!("i{k}_a")).to_vec(),
                    color: COIL_COLOURS[(k - 1) % COIL_COLOURS.len()],
                    points: false,
                })
                .collect(),
        }],
    )?;
    Ok(vec![paths, errors, currents])
}

fn windows(t: &Table, dir: &Path) -> Result<Vec<PathBuf>> {
    let method = t.text("method");
    let mut methods: Vec<String> = Vec::new();
    for m in method {
        if !methods.contains(m) {
            methods.push(m.clone());
        }
    }
    let colors = [BLUE_, RED, GREEN];
    // One line per allocation method of column `col` against the window number.
    let per_method = |col: &[f64]| -> Vec<Series> {
        methods
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let idx: Vec<usize> = (0..method.len()).filter(|&j| method[j] == *m).collect();
                Series {
                    label: m.as_str(),
                    x: (1..=idx.len()).map(|n| n as f64).collect(),
                    y: idx.iter().map(|&j| col[j]).collect(),
                    color: colors[i % 3],
                    points: false,
                }
            })
            .collect()
    };
    let std_panels: Vec<Panel> = ["x", "y", "z"]
        .iter()
        .map(|axis| Panel {
            title: format!("Brownian std, {axis}"),
            x_label: "window",
            y_label: "std [nm]",
            series: per_method(t.col(&format!("std_{axis}_nm"))),
        })
        .collect();
    let std_path = dir.join("windows_std.png");
    draw(&std_path, (1200, 1000), 3, 1, &std_panels)?;
    let series = per_method(t.col("current_norm_a"));
    let cur = dir.join("windows_current.png");
    draw(
        &cur,
        (1200, 500),
        1,
        1,
        &[Panel {
            title: "current norm per window".into(),
            x_label: "window",
            y_label: "|I| [A]",
            series,
        }],
    )?;
    Ok(vec![std_path, cur])
}

/// Run `magservo report`.
pub fn run(args: &ReportArgs) -> Result<String> {
    let t = Table::read(&args.csv)?;
    let dir = match &args.out_dir {
        Some(d) => d.clone(),
        None => args
            .csv
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let (kind, files) = if t.has(&["freq_hz", "theta_rad", "f_id_pn", "f_m_pn", "a_hat_m_per_n"]) {
        register_font()?;
        ("indentation (servo --task indent --out)", indent(&t, &dir)?)
    } else if t.has(&["t_s", "pos_x_um", "setpoint_x_um", "i1_a"])
        || t.has(&["t_s", "pos_x_um", "setpoint_x_um", "v1_v"])
    {
        register_font()?;
        ("recording ticks.csv", ticks(&t, &dir)?)
    } else if t.has(&["t_s", "r1_path_x_m", "r1_true_x_m", "r2_true_z_m", "i1_a"]) {
        register_font()?;
        (
            "multicoil servo (servo --task great-circles|vortex|letters --out)",
            multicoil(&t, &dir)?,
        )
    } else if t.has(&["method", "window", "std_x_nm", "current_norm_a"]) {
        register_font()?;
        ("grid/circles windows", windows(&t, &dir)?)
    } else {
        bail!(
            "{}: not a CSV `report` knows (header: {}); it reads `servo --task indent --out`, a \
             recording's ticks.csv, `servo --task grid|circles --out` and `servo --task \
             great-circles|vortex|letters --out`",
            args.csv.display(),
            t.names.join(",")
        );
    };
    let mut s = format!("{}: {kind}, {} rows\n", args.csv.display(), t.rows);
    for f in files {
        s.push_str(&format!("wrote {}\n", f.display()));
    }
    Ok(s)
}
