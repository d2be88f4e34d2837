//! Axial position by matching the bead's radial profile against a z look-up table (001 II.B,
//! its ref. \[31\]: the off-focus image is compared with an object-specific model).
//!
//! **Where it is used.** Profile matching searches the whole table, so it gives the first z of a
//! bead found from scratch, restarts z after a jump, and scores a table by leave-one-out; the
//! tracking path then refines z by fitting the table's model to the pixels themselves
//! ([`crate::fit3d`], via [`ZLut::frame_table`]), which uses each pixel with its own shot-noise
//! weight and costs no spline fit per frame.
//!
//! **Why radial profiles.** The off-focus image of a sphere on the optical axis of the
//! illumination is radially symmetric, so its whole z-information sits in the radial profile;
//! averaging each ring over its ~2πr pixels raises the signal-to-noise ratio by that factor and
//! makes the match independent of the sub-pixel x-y (the profile is taken about the registered
//! centre). The table stores radial profiles for the same reason: the 2-D model the tracking
//! fit uses is `T(|p − c|; z)`, a radial profile swept around the centre, which carries no
//! extra information on a symmetric bead but can be evaluated at every pixel's own radius (no
//! binning), and the same profiles give the x-y registration its template
//! ([`crate::register`]).
//!
//! **Table.** Each entry keeps the bead's mean radial profile (bins of `bin_px`, each pixel split
//! linearly between its two nearest bins) divided by its mean — the x-y template — and, for the
//! match, the same profile weighted by √r, zero-mean and unit-norm: a bin at radius r averages
//! ~2πr·Δr pixels, so its noise variance falls as 1/r and the √r weight makes the least-squares
//! match the maximum-likelihood one; the normalisation removes illumination level and gain.
//! Bins inside 2 px (too few pixels) are left out of the match.
//!
//! **Sub-step z.** Between entries the table is a continuous function of z: six-point
//! Lagrange interpolation of the profiles across the entries around each step (error
//! O(h⁶) in the step h; cubic interpolation's O(h⁴) left ~0.5 nm of periodic bias at 100 nm
//! steps). The match minimises `‖q − L(z)‖²` over z with Newton's method on the two steps next
//! to the best entry, using the 6×6 Gram matrix of the entries and their dot products with the
//! measured profile `q` (a handful of flops per iteration). A minimum within two entries of
//! either end of the table is reported as out of range, never extrapolated.

use magservo_core::Frame;

use crate::fit3d::FrameTable;
use crate::register::{pass, Bins, Template, TEMPLATE_STEP_PX};
use crate::VisionError;

/// Bins closer to the centre than this are left out of the z match, px.
pub const MIN_RADIUS_PX: f64 = 2.0;

/// Entries of the Lagrange interpolation across z.
const LAGRANGE: usize = 6;

/// Result of matching a profile against the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZMatch {
    /// Defocus, m; `None` outside the table's range.
    pub z_m: Option<f64>,
    /// Correlation of the profile with the table at the matched z, in [−1, 1].
    pub quality: f64,
}

/// A z look-up table: radial profiles at strictly increasing z.
#[derive(Debug, Clone, PartialEq)]
pub struct ZLut {
    z_m: Vec<f64>,
    /// Normalised match profiles.
    profiles: Vec<Vec<f64>>,
    /// x-y templates (mean profile / its mean).
    templates: Vec<Vec<f64>>,
    /// The mean profiles as given to [`ZLut::new`] (any gain), to rebuild the table exactly.
    raw: Vec<Vec<f64>>,
    /// The templates as continuous splines in r, for [`ZLut::frame_table`].
    fine: FineTables,
    bin_px: f64,
}

/// Normalise a mean profile for matching: √r weight, bins inside [`MIN_RADIUS_PX`] zeroed,
/// zero mean over the used bins, unit norm. `None` when flat or not finite.
pub fn match_profile_of(mean: &[f64], bin_px: f64) -> Option<Vec<f64>> {
    if mean.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let used = |i: usize| i as f64 * bin_px >= MIN_RADIUS_PX;
    let mut p: Vec<f64> = mean
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if used(i) {
                v * (i as f64 * bin_px).sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let n_used = (0..p.len()).filter(|&i| used(i)).count();
    if n_used == 0 {
        return None;
    }
    let m = (0..p.len()).filter(|&i| used(i)).map(|i| p[i]).sum::<f64>() / n_used as f64;
    (0..p.len()).filter(|&i| used(i)).for_each(|i| p[i] -= m);
    let n = p.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(n > 0.0 && n.is_finite()) {
        return None;
    }
    p.iter_mut().for_each(|v| *v /= n);
    Some(p)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Lagrange weights and their first two derivatives at z for nodes `zs`.
fn lagrange(zs: &[f64], z: f64) -> ([f64; LAGRANGE], [f64; LAGRANGE], [f64; LAGRANGE]) {
    let n = zs.len().min(LAGRANGE);
    let mut w = [0.0; LAGRANGE];
    let mut d1 = [0.0; LAGRANGE];
    let mut d2 = [0.0; LAGRANGE];
    for j in 0..n {
        // p(z) = Π_{m≠j} (z − z_m) with p' and p'' by the product rule, one factor at a time.
        let (mut p, mut p1, mut p2) = (1.0, 0.0, 0.0);
        let mut denom = 1.0;
        for (m, &zm) in zs.iter().enumerate().take(n) {
            if m != j {
                let f = z - zm;
                p2 = p2 * f + 2.0 * p1;
                p1 = p1 * f + p;
                p *= f;
                denom *= zs[j] - zm;
            }
        }
        w[j] = p / denom;
        d1[j] = p1 / denom;
        d2[j] = p2 / denom;
    }
    (w, d1, d2)
}

/// Most entries a table may have (a 20 µm stack in 5 nm steps): bounds its memory, about
/// 2 × 8 bytes per [`crate::register::TEMPLATE_STEP_PX`] of radius per entry.
pub const MAX_ENTRIES: usize = 4000;

impl ZLut {
    /// A validated table from x-y templates (mean radial profiles, any gain) at strictly
    /// increasing z (|z| ≤ 1 m): 6 to [`MAX_ENTRIES`] entries, equal lengths, finite, not flat, bins and
    /// radius within [`crate::register::Bins::for_radius`]'s ranges.
    pub fn new(z_m: Vec<f64>, templates: Vec<Vec<f64>>, bin_px: f64) -> Result<Self, VisionError> {
        let bad = |s: String| Err(VisionError::BadLut(s));
        if z_m.len() < LAGRANGE || z_m.len() != templates.len() {
            return bad(format!(
                "{} z values for {} profiles (need >= {LAGRANGE})",
                z_m.len(),
                templates.len()
            ));
        }
        // A microscope's focus travel is millimetres: |z| ≤ 1 m keeps every step finite.
        if let Some(i) = z_m.iter().position(|z| !z.is_finite() || z.abs() > 1.0) {
            return bad(format!(
                "z of entry {i} is {} m: must be finite, |z| <= 1 m",
                z_m[i]
            ));
        }
        if let Some(i) = z_m
            .windows(2)
            .position(|w| w[0].is_nan() || w[1].is_nan() || w[1] <= w[0])
        {
            return bad(format!("z is not strictly increasing at entry {}", i + 1));
        }
        if z_m.len() > MAX_ENTRIES {
            return bad(format!(
                "{} entries: at most {MAX_ENTRIES} are read",
                z_m.len()
            ));
        }
        use crate::register::{MAX_BIN_PX, MAX_RADIUS_PX, MIN_BIN_PX};
        if !(bin_px.is_finite() && (MIN_BIN_PX..=MAX_BIN_PX).contains(&bin_px)) {
            return bad(format!(
                "bin size {bin_px} px: must be {MIN_BIN_PX} to {MAX_BIN_PX} px"
            ));
        }
        let n = templates[0].len();
        if n < 8 {
            return bad(format!("{n} radial bins (need >= 8)"));
        }
        if (n as f64 - 1.0) * bin_px > MAX_RADIUS_PX {
            return bad(format!(
                "{n} bins of {bin_px} px reach {} px: at most {MAX_RADIUS_PX} px",
                (n as f64 - 1.0) * bin_px
            ));
        }
        let mut t_out: Vec<Vec<f64>> = Vec::with_capacity(templates.len());
        let mut profiles = Vec::with_capacity(templates.len());
        let mut raw = Vec::with_capacity(templates.len());
        for (i, t) in templates.into_iter().enumerate() {
            let mean = t.iter().sum::<f64>() / n as f64;
            let p = (t.len() == n
                && t.iter().all(|v| v.is_finite())
                && mean.is_finite()
                && mean != 0.0)
                .then(|| match_profile_of(&t, bin_px))
                .flatten();
            let Some(p) = p else {
                return bad(format!(
                    "profile {i} (z = {:.4} µm) has the wrong length, a NaN, or is flat",
                    z_m[i] * 1e6
                ));
            };
            profiles.push(p);
            t_out.push(t.iter().map(|v| v / mean).collect());
            raw.push(t);
        }
        let fine = FineTables::new(&t_out, bin_px);
        Ok(Self {
            z_m,
            profiles,
            templates: t_out,
            raw,
            fine,
            bin_px,
        })
    }

    /// Build a table from a z-stack: frame i shows the bead at defocus `z_m[i]`, near (x, y)
    /// px, with `n_bins` bins of `bin_px`. Each frame's centre is registered against the
    /// frame's own radial profile (three passes), so the table needs no model.
    pub fn from_stack(
        frames: &[Frame],
        z_m: &[f64],
        x: f64,
        y: f64,
        n_bins: usize,
        bin_px: f64,
    ) -> Result<Self, VisionError> {
        if frames.len() != z_m.len() {
            return Err(VisionError::BadLut(format!(
                "{} frames for {} z values",
                frames.len(),
                z_m.len()
            )));
        }
        let bins = Bins { n: n_bins, bin_px };
        let templates = frames
            .iter()
            .map(|f| {
                own_profile(f, x, y, bins).ok_or_else(|| {
                    VisionError::BadLut(format!(
                        "z-stack frame {}: the bead's {:.0} px disc near ({x:.1}, {y:.1}) \
                         leaves the {}x{} frame or has no profile",
                        f.index,
                        bins.r_max_px(),
                        f.width,
                        f.height
                    ))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Self::new(z_m.to_vec(), templates, bin_px)
    }

    /// Normalised match profile of entry `i`.
    pub fn profile(&self, i: usize) -> &[f64] {
        &self.profiles[i]
    }
    /// x-y template bins of entry `i` (mean profile / its mean).
    pub fn template_bins(&self, i: usize) -> &[f64] {
        &self.templates[i]
    }
    /// Mean profile of entry `i` as given to [`ZLut::new`]: `ZLut::new` of every entry's z,
    /// raw profile and [`ZLut::bin_px`] rebuilds this very table, bit for bit.
    pub fn raw_profile(&self, i: usize) -> &[f64] {
        &self.raw[i]
    }
    /// The z of every entry, m.
    pub fn z_values_m(&self) -> &[f64] {
        &self.z_m
    }
    /// Number of radial bins.
    pub fn n_bins(&self) -> usize {
        self.profiles[0].len()
    }
    /// Radial bin width, px.
    pub fn bin_px(&self) -> f64 {
        self.bin_px
    }
    /// The radial binning.
    pub fn bins(&self) -> Bins {
        Bins {
            n: self.n_bins(),
            bin_px: self.bin_px,
        }
    }
    /// The mean z step between entries, m.
    pub fn mean_step_m(&self) -> f64 {
        let (first, last) = self.range_m();
        (last - first) / (self.z_m.len() - 1) as f64
    }
    /// (first, last) z of the table, m.
    pub fn range_m(&self) -> (f64, f64) {
        (self.z_m[0], self.z_m[self.z_m.len() - 1])
    }
    /// (first, last) z the match reports, m: two entries in from each end, where the
    /// six-point interpolation has its nodes on both sides.
    pub fn usable_range_m(&self) -> (f64, f64) {
        let n = self.z_m.len();
        (self.z_m[2], self.z_m[n - 3])
    }

    /// The first node of the six-point stencil of the step [z_k, z_{k+1}].
    fn stencil(&self, k: usize) -> Option<usize> {
        let n = self.z_m.len();
        (k >= 2 && k + 3 < n).then(|| k - 2)
    }

    /// Minimise ‖q − L(z)‖² over the step [z_k, z_{k+1}]: (z, distance²).
    // Index loops over the 6×6 Gram matrix read like the formulas.
    #[allow(clippy::needless_range_loop)]
    fn refine_in_step(&self, q: &[f64], k: usize) -> Option<(f64, f64)> {
        let s = self.stencil(k)?;
        let zs = &self.z_m[s..s + LAGRANGE];
        let c: Vec<f64> = (0..LAGRANGE)
            .map(|j| dot(q, &self.profiles[s + j]))
            .collect();
        let mut g = [[0.0; LAGRANGE]; LAGRANGE];
        for a in 0..LAGRANGE {
            for b in a..LAGRANGE {
                let v = dot(&self.profiles[s + a], &self.profiles[s + b]);
                g[a][b] = v;
                g[b][a] = v;
            }
        }
        let qq = dot(q, q);
        let d2 = |w: &[f64; LAGRANGE]| -> f64 {
            let mut v = qq;
            for a in 0..LAGRANGE {
                v -= 2.0 * w[a] * c[a];
                for b in 0..LAGRANGE {
                    v += w[a] * w[b] * g[a][b];
                }
            }
            v
        };
        let (lo, hi) = (self.z_m[k], self.z_m[k + 1]);
        // Start from the better end or the middle, then Newton (clamped to the step).
        let mut z = [lo, 0.5 * (lo + hi), hi]
            .into_iter()
            .min_by(|a, b| d2(&lagrange(zs, *a).0).total_cmp(&d2(&lagrange(zs, *b).0)))
            .unwrap_or(lo);
        for _ in 0..20 {
            let (w, w1, w2) = lagrange(zs, z);
            // f = ‖q − Σ w P‖²: f' = −2 Σ w1 c + 2 Σ w1 G w; f'' = −2 Σ w2 c + 2(Σ w2 G w + Σ w1 G w1).
            let mut f1 = 0.0;
            let mut f2 = 0.0;
            for a in 0..LAGRANGE {
                f1 -= 2.0 * w1[a] * c[a];
                f2 -= 2.0 * w2[a] * c[a];
                for b in 0..LAGRANGE {
                    f1 += 2.0 * w1[a] * g[a][b] * w[b];
                    f2 += 2.0 * (w2[a] * g[a][b] * w[b] + w1[a] * g[a][b] * w1[b]);
                }
            }
            if f2.is_nan() || f2 <= 0.0 {
                break;
            }
            let next = (z - f1 / f2).clamp(lo, hi);
            let done = (next - z).abs() < 1e-6 * (hi - lo);
            z = next;
            if done {
                break;
            }
        }
        Some((z, d2(&lagrange(zs, z).0)))
    }

    /// Match a normalised profile (from [`match_profile_of`] with this table's bins).
    pub fn match_profile(&self, q: &[f64]) -> ZMatch {
        let d2: Vec<f64> = self
            .profiles
            .iter()
            .map(|p| 2.0 - 2.0 * dot(p, q))
            .collect();
        let (k, &best) = d2
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap_or((0, &f64::INFINITY));
        let grid_quality = 1.0 - best / 2.0;
        let candidates = [k.checked_sub(1), Some(k)];
        let refined = candidates
            .into_iter()
            .flatten()
            .filter_map(|s| self.refine_in_step(q, s))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match refined {
            Some((z, e)) => {
                let (lo, hi) = self.usable_range_m();
                // At the usable range's ends the minimum is clamped: out of range.
                let inside = z > lo && z < hi;
                ZMatch {
                    z_m: inside.then_some(z),
                    quality: (1.0 - e / 2.0).max(grid_quality),
                }
            }
            None => ZMatch {
                z_m: None,
                quality: grid_quality,
            },
        }
    }

    /// The continuous 2-D model at `z_m` for [`crate::fit3d::pass_3d`]: the template, its
    /// radial derivative and its z derivative (six-point Lagrange across the entries), with the
    /// fit weight divided by the shot noise `background + gain·T` of `model = (gain,
    /// background)` (the taper alone without one). `None` outside the usable range.
    pub fn frame_table(&self, z_m: f64, model: Option<(f64, f64)>) -> Option<FrameTable> {
        let (lo, hi) = self.usable_range_m();
        if !(z_m >= lo && z_m < hi) {
            return None;
        }
        let k = self.z_m.windows(2).position(|w| z_m < w[1])?;
        let s = self.stencil(k)?;
        let (w, d1, _) = lagrange(&self.z_m[s..s + LAGRANGE], z_m);
        let h = self.z_m[k + 1] - self.z_m[k];
        let f = &self.fine;
        let m = f.taper.len();
        let (a0, b0) = model.unwrap_or((0.0, 0.0));
        let mut t = vec![0.0f32; m + 1];
        let mut q = vec![0.0f32; m + 1];
        let mut tz = vec![0.0f32; m + 1];
        let wf: [f32; LAGRANGE] = std::array::from_fn(|j| w[j] as f32);
        let df: [f32; LAGRANGE] = std::array::from_fn(|j| (d1[j] * h) as f32);
        let ts: [&[f32]; LAGRANGE] = std::array::from_fn(|j| &f.t[s + j][..m]);
        let gs: [&[f32]; LAGRANGE] = std::array::from_fn(|j| &f.g[s + j][..m]);
        for i in 0..m {
            let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
            for j in 0..LAGRANGE {
                a += wf[j] * ts[j][i];
                b += wf[j] * gs[j][i];
                c += df[j] * ts[j][i];
            }
            t[i] = a;
            q[i] = -b;
            tz[i] = c;
        }
        // The last entry repeats (its increment is zero, as in the templates).
        for v in [&mut t, &mut q, &mut tz] {
            v[m] = v[m - 1];
        }
        let mut wt: Vec<f32> = match model {
            Some(_) => f
                .taper
                .iter()
                .zip(&t)
                .map(|(&e, &tj)| e / (b0 as f32 + a0 as f32 * tj).max(1.0))
                .collect(),
            None => f.taper.clone(),
        };
        wt.push(wt[m - 1]);
        let entries = t
            .windows(2)
            .zip(q.windows(2))
            .zip(wt.windows(2))
            .zip(tz.windows(2))
            .map(|(((t, q), w), z)| {
                [
                    t[0],
                    t[1] - t[0],
                    q[0],
                    q[1] - q[0],
                    w[0],
                    w[1] - w[0],
                    z[0],
                    z[1] - z[0],
                ]
            })
            .collect();
        Some(FrameTable {
            entries,
            r_max_px: self.bins().r_max_px().min(f.r_max_px),
            inv_step: 1.0 / TEMPLATE_STEP_PX,
            model: (a0, b0),
            dz_m: h,
        })
    }

    /// Profile the frame about (x, y) and match it. `None` when the disc leaves the frame.
    pub fn locate_z(&self, frame: &Frame, x: f64, y: f64) -> Option<ZMatch> {
        let p = pass(frame, x, y, self.bins(), None)?;
        let q = match_profile_of(&p.profile, self.bin_px)?;
        Some(self.match_profile(&q))
    }

    /// Write the table as CSV: `# magservo z-lut v1` and `# bin_px = ...` comment lines, a
    /// header `z_um,r_0.00,r_0.50,...` (bin radii in px), one row per entry with the template.
    pub fn to_csv(&self) -> String {
        let mut w = csv::Writer::from_writer(Vec::new());
        let header = std::iter::once("z_um".to_owned())
            .chain((0..self.n_bins()).map(|i| format!("r_{:.2}", i as f64 * self.bin_px)));
        // Writing to memory cannot fail; every record is as long as the header.
        w.write_record(header).expect("CSV into memory");
        for (z, t) in self.z_m.iter().zip(&self.templates) {
            let row =
                std::iter::once((z * 1e6).to_string()).chain(t.iter().map(|v| format!("{v:.9}")));
            w.write_record(row).expect("CSV into memory");
        }
        let body = String::from_utf8(w.into_inner().expect("CSV into memory")).expect("UTF-8");
        format!("# magservo z-lut v1\n# bin_px = {}\n{body}", self.bin_px)
    }

    /// Read a table written by [`ZLut::to_csv`] (CSV by the `csv` crate, `#` lines are
    /// comments, cells trimmed); errors name the line and, for a cell, its column. Every row
    /// has the header's length; the values' ranges are checked by [`ZLut::new`].
    pub fn from_csv(text: &str) -> Result<Self, VisionError> {
        let bad = |line: u64, why: String| VisionError::BadLut(format!("line {line}: {why}"));
        let csv_bad = |e: csv::Error| {
            let line = e.position().map_or(0, csv::Position::line);
            match e.kind() {
                csv::ErrorKind::UnequalLengths {
                    expected_len, len, ..
                } => bad(
                    line,
                    format!("{len} cells where the header has {expected_len}"),
                ),
                _ => bad(line, e.to_string()),
            }
        };
        let mut bin_px = None;
        let mut header_line = 0;
        for (i, line) in (1u64..).zip(text.lines()) {
            let line = line.trim();
            if let Some(c) = line.strip_prefix('#') {
                let key = c.trim().strip_prefix("bin_px");
                if let Some(v) = key.and_then(|r| r.trim_start().strip_prefix('=')) {
                    let v = v.trim();
                    let parsed = v.parse::<f64>();
                    bin_px = Some(parsed.map_err(|e| bad(i, format!("bin_px {v:?}: {e}")))?);
                }
            } else if header_line == 0 && !line.is_empty() {
                header_line = i;
            }
        }
        let mut rdr = csv::ReaderBuilder::new()
            .comment(Some(b'#'))
            .trim(csv::Trim::All)
            .from_reader(text.as_bytes());
        let header = rdr.headers().map_err(csv_bad)?.clone();
        if header.get(0) != Some("z_um") {
            return Err(bad(header_line, "expected the header z_um,r_...".into()));
        }
        if header.len() < 2 {
            return Err(bad(header_line, "no profile columns (r_...)".into()));
        }
        let mut z = Vec::new();
        let mut t = Vec::new();
        for record in rdr.records() {
            let record = record.map_err(csv_bad)?;
            let line = record.position().map_or(0, csv::Position::line);
            let vals: Vec<f64> = record
                .iter()
                .zip(header.iter())
                .map(|(v, name)| {
                    v.parse::<f64>()
                        .map_err(|e| bad(line, format!("column {name}: {v:?}: {e}")))
                })
                .collect::<Result<_, _>>()?;
            z.push(vals[0] * 1e-6);
            t.push(vals[1..].to_vec());
        }
        let bin_px = bin_px.ok_or_else(|| VisionError::BadLut("no '# bin_px = ' line".into()))?;
        Self::new(z, t, bin_px)
    }
}

/// Each entry's template as contiguous `f32` tables every [`TEMPLATE_STEP_PX`]: T and T'/r
/// ([`Template`]), and the common fit-weight taper.
#[derive(Debug, Clone, PartialEq)]
struct FineTables {
    t: Vec<Vec<f32>>,
    g: Vec<Vec<f32>>,
    taper: Vec<f32>,
    r_max_px: f64,
}

impl FineTables {
    fn new(templates: &[Vec<f64>], bin_px: f64) -> Self {
        let fine: Vec<Template> = templates
            .iter()
            .map(|t| Template::from_bins(t, bin_px))
            .collect();
        let col = |t: &Template, k: usize| t.lut.iter().map(|e| e[k] as f32).collect();
        Self {
            t: fine.iter().map(|t| col(t, 0)).collect(),
            g: fine.iter().map(|t| col(t, 2)).collect(),
            taper: col(&fine[0], 4),
            r_max_px: fine[0].r_max_px(),
        }
    }
}

/// The mean radial profile of a bead near (x, y), centred by registering the frame against its
/// own profile (three Gauss–Newton passes from the mirror-symmetry centre).
pub fn own_profile(frame: &Frame, x: f64, y: f64, bins: Bins) -> Option<Vec<f64>> {
    let half = (bins.r_max_px() * 0.5).max(4.0) as usize;
    let (cx, cy) = crate::xy::symmetric_centre(frame, x, y, half).unwrap_or((x, y));
    let (cx, cy, _) = crate::locate::locate_xy_own(frame, cx, cy, bins, 3).ok()?;
    let profile = pass(frame, cx, cy, bins, None)?.profile;
    profile.iter().all(|v| v.is_finite()).then_some(profile)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lagrange_reproduces_quintics_and_its_derivatives() {
        let zs = [0.0, 1.0, 2.5, 3.0, 4.2, 5.0];
        let f = |z: f64| 1.0 + z - 0.3 * z.powi(3) + 0.01 * z.powi(5);
        let f1 = |z: f64| 1.0 - 0.9 * z * z + 0.05 * z.powi(4);
        let f2 = |z: f64| -1.8 * z + 0.2 * z.powi(3);
        let z = 2.7;
        let (w, d1, d2) = lagrange(&zs, z);
        let s = |w: &[f64; 6]| -> f64 { (0..6).map(|j| w[j] * f(zs[j])).sum() };
        assert!((s(&w) - f(z)).abs() < 1e-10);
        assert!((s(&d1) - f1(z)).abs() < 1e-9);
        assert!((s(&d2) - f2(z)).abs() < 1e-8);
    }

    #[test]
    fn rejects_bad_tables_with_the_reason() {
        let t = |k: f64| {
            (0..20)
                .map(|i| 1.0 + (i as f64 * k).cos())
                .collect::<Vec<f64>>()
        };
        let good: Vec<Vec<f64>> = (0..6).map(|i| t(0.1 + i as f64 * 0.05)).collect();
        let z: Vec<f64> = (0..6).map(|i| i as f64 * 1e-7).collect();
        assert!(ZLut::new(z.clone(), good.clone(), 0.5).is_ok());
        let mut zbad = z.clone();
        zbad.swap(2, 3);
        let e = ZLut::new(zbad, good.clone(), 0.5).unwrap_err();
        assert!(e.to_string().contains("entry 3"), "{e}");
        let mut nan = good.clone();
        nan[4][3] = f64::NAN;
        let e = ZLut::new(z.clone(), nan, 0.5).unwrap_err();
        assert!(e.to_string().contains("profile 4"), "{e}");
        assert!(ZLut::new(z[..5].to_vec(), good[..5].to_vec(), 0.5).is_err());
        // "-3.4E9999" µm parses to -inf (found by `cargo fuzz run lut_csv`).
        let mut inf = z.clone();
        inf[0] = f64::NEG_INFINITY;
        let e = ZLut::new(inf, good.clone(), 0.5).unwrap_err();
        assert!(e.to_string().contains("entry 0"), "{e}");
    }

    #[test]
    fn csv_round_trip_and_line_numbers_in_errors() {
        let t = |k: f64| {
            (0..20)
                .map(|i| 1.0 + (i as f64 * k).cos())
                .collect::<Vec<f64>>()
        };
        let lut = ZLut::new(
            (0..7).map(|i| 1e-6 + i as f64 * 1e-7).collect(),
            (0..7).map(|i| t(0.1 + i as f64 * 0.05)).collect(),
            0.5,
        )
        .unwrap();
        let back = ZLut::from_csv(&lut.to_csv()).unwrap();
        assert_eq!(back.n_bins(), 20);
        for (a, b) in back.z_values_m().iter().zip(lut.z_values_m()) {
            assert!((a - b).abs() < 1e-15);
        }
        let text = lut.to_csv();
        let row = text.replacen("1.1,", "1.1,oops,", 1);
        let e = ZLut::from_csv(&row).unwrap_err().to_string();
        assert!(
            e.contains("line 5") && e.contains("22 cells where the header has 21"),
            "{e}"
        );
        let cell = text.replacen("1.1,", "1.1,oops", 1);
        let e = ZLut::from_csv(&cell).unwrap_err().to_string();
        assert!(
            e.contains("line 5") && e.contains("column r_0.00") && e.contains("oops"),
            "{e}"
        );
        let e = ZLut::from_csv(&text.replacen("z_um", "x_um", 1)).unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
        let e = ZLut::from_csv(&text.replacen("# bin_px = 0.5", "# bin_px = abc", 1));
        assert!(e.unwrap_err().to_string().contains("line 2"));
    }
}
