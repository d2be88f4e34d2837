//! 3-D localisation of one bead: x, y and z by the joint fit of the look-up table's 2-D model
//! ([`crate::fit3d`]; continuous registration in x-y, 001 II.B ref. \[30\], model matching in z,
//! ref. \[31\]).
//!
//! Each pass works about the current centre and z: one Gauss–Newton step of (gain, background,
//! c, z), weighted by the shot noise of the last fitted model. A weighted step below
//! [`Localizer::converged_px`] and [`Localizer::converged_z_m`] ends the frame: tracking a bead
//! that moves a few hundredths of a pixel per frame (the servo's) takes one pass when the
//! previous frame's fit is passed in ([`Localizer::locate_tracked`]), a larger move two or
//! three. Without a z hint, and when a step in z exceeds a table step, z (re)starts from a quick
//! radial profile matched against the whole table ([`crate::zlut`]); outside the table x-y come
//! from the bead's own profile as template ([`crate::register`]) and z is `None`.

use magservo_core::Frame;

use crate::fit3d::pass_3d_rows;
use crate::register::{binned_profile, pass, pass_weighted, Template};
use crate::zlut::{match_profile_of, ZLut};

/// One bead's position in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Localization {
    /// Column of the centre, px.
    pub x_px: f64,
    /// Row of the centre, px.
    pub y_px: f64,
    /// Defocus, m; `None` outside the table's usable range.
    pub z_m: Option<f64>,
    /// R² of the last pass's fit: the fraction of the disc's shot-noise-weighted variance the
    /// table's model explains (~1 for a clean bead). Outside the table, the correlation of the
    /// bead's radial profile with the table's nearest entry.
    pub quality: f64,
    /// Size of the last centre correction, px (a convergence figure).
    pub last_step_px: f64,
    /// The fitted (gain, background): pass it to the next frame's
    /// [`Localizer::locate_tracked`].
    pub fit: Option<(f64, f64)>,
}

/// Why a bead could not be located.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LocateFailure {
    /// The disc around the bead leaves the frame.
    Outside,
    /// The fit broke down (flat ROI, singular equations).
    NoFit,
}

/// 3-D localiser built on a z look-up table.
#[derive(Debug, Clone)]
pub struct Localizer {
    lut: ZLut,
    /// Most registration passes per frame (default 3; the bias tests use 6).
    pub passes: usize,
    /// A weighted pass whose centre correction is below this ends the frame, px (default 0.05:
    /// one Gauss–Newton step leaves ~0.2% of its start offset, measured with a template 20 nm
    /// off in z, so ≤ 1e-4 px, a sixth of the shot-noise std at 10⁴ e⁻; 0 runs every pass).
    pub converged_px: f64,
    /// ... and whose z correction is below this, m (default 10 nm: one pass from 10 nm off
    /// leaves 0.015–0.022 nm, measured in tests/accuracy.rs; 0 runs every pass).
    pub converged_z_m: f64,
}

impl Localizer {
    /// A localiser with up to three passes per frame, ending at a 0.05 px step.
    pub fn new(lut: ZLut) -> Self {
        Self {
            lut,
            passes: 3,
            converged_px: 0.05,
            converged_z_m: 10e-9,
        }
    }

    /// The table.
    pub fn lut(&self) -> &ZLut {
        &self.lut
    }

    /// Locate the bead near (x0, y0) px; `z_hint` (m) is the bead's z in the previous frame.
    pub fn locate(
        &self,
        frame: &Frame,
        x0: f64,
        y0: f64,
        z_hint: Option<f64>,
    ) -> Result<Localization, LocateFailure> {
        self.locate_tracked(frame, x0, y0, z_hint, None)
    }

    /// [`Localizer::locate`] with the previous frame's fitted (gain, background), which
    /// weights the first pass by shot noise too (see [`Localization::fit`]).
    pub fn locate_tracked(
        &self,
        frame: &Frame,
        x0: f64,
        y0: f64,
        z_hint: Option<f64>,
        fit_hint: Option<(f64, f64)>,
    ) -> Result<Localization, LocateFailure> {
        let (mut cx, mut cy) = (x0, y0);
        let mut z = z_hint;
        let mut quality = f64::NAN;
        if z.is_none() {
            (z, quality) = self.seed_z(frame, cx, cy)?;
        }
        let Some(z0) = z else {
            // Outside the table: x-y against the bead's own profile, z reported as None.
            return self.locate_outside(frame, cx, cy, quality);
        };
        // Each pass: one Gauss–Newton step of (a, b, c, z) against the table's 2-D model at the
        // current z (weighted by the last fitted model's shot noise, unweighted when there is
        // none).
        let mut z = z0;
        let mut weights = fit_hint.filter(|w| w.0 > 0.0);
        let mut last = f64::NAN;
        let mut reseeded = false;
        let passes = self.passes.max(1);
        for k in 0..passes {
            let Some(table) = self.lut.frame_table(z, weights) else {
                // Left the table's usable range: x-y alone, z reported as None.
                return self.locate_outside(frame, cx, cy, quality);
            };
            // Without a fitted model a pass only seeds the weights and the start of the next:
            // every third row does (unless it is the last).
            let row_step = if weights.is_some() || k + 1 == passes {
                1
            } else {
                3
            };
            let step = pass_3d_rows(frame, cx, cy, &table, row_step).ok_or_else(|| {
                if crate::kernel::Disc::new(frame, cx, cy, table.r_max_px).is_none() {
                    LocateFailure::Outside
                } else {
                    LocateFailure::NoFit
                }
            })?;
            if !(step.dx.is_finite() && step.dy.is_finite() && step.dz_m.is_finite()) {
                return Err(LocateFailure::NoFit);
            }
            let was_weighted = weights.is_some();
            weights = (step.gain > 0.0).then_some((step.gain, step.background));
            quality = step.r_squared;
            // A wild step (lost bead, wrong template) is capped; the next pass refines.
            let len = step.dx.hypot(step.dy);
            let cap = if len > 2.0 { 2.0 / len } else { 1.0 };
            cx += step.dx * cap;
            cy += step.dy * cap;
            last = len;
            if step.dz_m.abs() > table.dz_m && !reseeded {
                // More than a table step from the hint (a jump in z, or a wrong hint): the
                // local fit may not reach it, so z restarts from the profile match over the
                // whole table (once per frame).
                reseeded = true;
                match self.seed_z(frame, cx, cy)? {
                    (Some(zm), _) => z = zm,
                    (None, q) => return self.locate_outside(frame, cx, cy, q),
                }
                continue;
            }
            z += step.dz_m;
            // Done once a shot-noise-weighted step is small in x-y and z.
            if was_weighted && len < self.converged_px && step.dz_m.abs() < self.converged_z_m {
                break;
            }
        }
        let (lo, hi) = self.lut.usable_range_m();
        Ok(Localization {
            x_px: cx,
            y_px: cy,
            z_m: (z > lo && z < hi).then_some(z),
            quality,
            last_step_px: last,
            fit: weights,
        })
    }

    /// z to start the fit from, with the match's correlation: the bead's radial profile by bin
    /// means over every eighth row ([`crate::register::binned_profile`]; a seed within a few
    /// nm, which the fit then refines) matched against the whole table. `None` outside it.
    fn seed_z(&self, frame: &Frame, cx: f64, cy: f64) -> Result<(Option<f64>, f64), LocateFailure> {
        let bins = self.lut.bins();
        let p = binned_profile(frame, cx, cy, bins, 8).ok_or(LocateFailure::Outside)?;
        let q = match_profile_of(&p, bins.bin_px).ok_or(LocateFailure::NoFit)?;
        let m = self.lut.match_profile(&q);
        Ok((m.z_m, m.quality))
    }

    /// x-y of a bead outside the table: registered against its own profile, z `None`.
    fn locate_outside(
        &self,
        frame: &Frame,
        x0: f64,
        y0: f64,
        quality: f64,
    ) -> Result<Localization, LocateFailure> {
        let bins = self.lut.bins();
        let template = own_template(frame, x0, y0, bins)?;
        let (mut cx, mut cy) = (x0, y0);
        let mut weights = None;
        let mut last = f64::NAN;
        for _ in 0..self.passes.max(1) {
            let p = pass_weighted(frame, cx, cy, bins, Some(&template), weights)
                .ok_or(LocateFailure::Outside)?;
            let step = p.step.ok_or(LocateFailure::NoFit)?;
            if !(step.dx.is_finite() && step.dy.is_finite()) {
                return Err(LocateFailure::NoFit);
            }
            let was_weighted = weights.is_some();
            weights = (step.gain > 0.0).then_some((step.gain, step.background));
            let len = step.dx.hypot(step.dy);
            let cap = if len > 2.0 { 2.0 / len } else { 1.0 };
            cx += step.dx * cap;
            cy += step.dy * cap;
            last = len;
            if was_weighted && len < self.converged_px {
                break;
            }
        }
        Ok(Localization {
            x_px: cx,
            y_px: cy,
            z_m: None,
            quality,
            last_step_px: last,
            fit: weights,
        })
    }
}

/// The bead's own radial profile about (cx, cy) as a registration template.
pub fn own_template(
    frame: &Frame,
    cx: f64,
    cy: f64,
    bins: crate::register::Bins,
) -> Result<Template, LocateFailure> {
    let p = pass(frame, cx, cy, bins, None).ok_or(LocateFailure::Outside)?;
    if p.profile.iter().any(|v| !v.is_finite()) {
        return Err(LocateFailure::NoFit);
    }
    Ok(Template::from_bins(&p.profile, bins.bin_px))
}

/// x-y of a bead without a look-up table: each pass registers the ROI against the bead's own
/// radial profile in this frame (measured about the current centre; unweighted fit). Returns
/// (x, y, R²), R² the
/// fraction of the disc's variance the symmetric model explains (1 for a clean bead).
pub fn locate_xy_own(
    frame: &Frame,
    x0: f64,
    y0: f64,
    bins: crate::register::Bins,
    passes: usize,
) -> Result<(f64, f64, f64), LocateFailure> {
    let (mut cx, mut cy) = (x0, y0);
    let mut r2 = f64::NAN;
    for _ in 0..passes.max(1) {
        let t = own_template(frame, cx, cy, bins)?;
        let p = pass(frame, cx, cy, bins, Some(&t)).ok_or(LocateFailure::Outside)?;
        let step = p.step.ok_or(LocateFailure::NoFit)?;
        if !(step.dx.is_finite() && step.dy.is_finite()) {
            return Err(LocateFailure::NoFit);
        }
        let spread = {
            let m = p.profile.iter().sum::<f64>() / p.profile.len() as f64;
            p.profile.iter().map(|v| (v - m).powi(2)).sum::<f64>() / p.profile.len() as f64
        };
        r2 = if spread > 0.0 {
            (1.0 - step.residual_rms.powi(2) / spread).clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let len = step.dx.hypot(step.dy);
        let cap = if len > 2.0 { 2.0 / len } else { 1.0 };
        cx += step.dx * cap;
        cy += step.dy * cap;
    }
    Ok((cx, cy, r2))
}
