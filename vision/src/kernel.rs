//! The per-pixel sums of [`crate::fit3d`]: one table lookup and 23 products per pixel.
//!
//! Two implementations of the same sums: [`accumulate_scalar`] in `f64` (the reference, and the
//! path on CPUs without AVX2), and an AVX2 + FMA kernel (`kernel_avx2`) that takes eight
//! pixels at a time in `f32` and adds each row's sums into `f64`. Single precision is enough
//! within a row: the residual is formed about the previous fit (`e = v − b₀ − a₀T`, a few DN),
//! the geometry relative to the centre (`dx` ≤ 60 px: 4·10⁻⁶ px of rounding), and a row adds at
//! most 16 terms per lane; a test checks the two against each other.

use magservo_core::Frame;

use crate::fit3d::FrameTable;

/// Number of sums: 8 of the normal matrix (its even block and the position diagonal, see
/// [`crate::fit3d`]), 5 of the right-hand side, Σwe², Σwd, Σwd².
pub const NSUMS: usize = 16;

/// The pixels strictly inside the disc |p − c| < R, row by row.
#[derive(Debug, Clone, Copy)]
pub struct Disc<'a> {
    pub(crate) frame: &'a Frame,
    pub(crate) cx: f64,
    pub(crate) cy: f64,
    pub(crate) r_max: f64,
    pub(crate) rows: (usize, usize),
    pub(crate) cols: (usize, usize),
    /// Every `row_step`-th row is summed (1: all).
    pub(crate) row_step: usize,
}

impl<'a> Disc<'a> {
    /// `None` when the disc leaves the frame (or the centre is not finite).
    pub fn new(frame: &'a Frame, cx: f64, cy: f64, r_max: f64) -> Option<Self> {
        // Pixels strictly inside the disc: ceil(c − R) ..= floor(c + R), exclusive at integers.
        let lo = |c: f64| {
            let v = (c - r_max).ceil();
            if v == c - r_max {
                v + 1.0
            } else {
                v
            }
        };
        let hi = |c: f64| {
            let v = (c + r_max).floor();
            if v == c + r_max {
                v - 1.0
            } else {
                v
            }
        };
        let (c0, r0, c1, r1) = (lo(cx), lo(cy), hi(cx), hi(cy));
        if !(c0 >= 0.0 && r0 >= 0.0 && c1 < frame.width as f64 && r1 < frame.height as f64) {
            return None;
        }
        Some(Self {
            frame,
            cx,
            cy,
            r_max,
            rows: (r0 as usize, r1 as usize),
            cols: (c0 as usize, c1 as usize),
            row_step: 1,
        })
    }

    /// This row's first and last column inside the disc, with its dy; `None` when it misses.
    #[inline]
    pub(crate) fn span(&self, row: usize) -> Option<(usize, usize, f64)> {
        let dy = row as f64 - self.cy;
        let r2 = self.r_max * self.r_max;
        let dy2 = dy * dy;
        if dy2 >= r2 {
            return None;
        }
        let half = (r2 - dy2).sqrt();
        let a0 = (self.cx - half).ceil().max(self.cols.0 as f64) as usize;
        let a1 = (self.cx + half).floor().min(self.cols.1 as f64) as usize;
        (a0 <= a1).then_some((a0, a1, dy))
    }

    /// Call `f(col, dx, dy, r², value)` for every pixel strictly inside the disc, row by row
    /// (every `row_step`-th row): the scalar walk that the sums, the spline profile and the
    /// binned profile share.
    #[inline]
    pub(crate) fn for_each(&self, mut f: impl FnMut(usize, f64, f64, f64, u16)) {
        let r2_max = self.r_max * self.r_max;
        let width = self.frame.width;
        for row in (self.rows.0..=self.rows.1).step_by(self.row_step) {
            let Some((c0, c1, dy)) = self.span(row) else {
                continue;
            };
            let line = &self.frame.pixels[row * width..(row + 1) * width];
            for (col, &pix) in line.iter().enumerate().take(c1 + 1).skip(c0) {
                let dx = col as f64 - self.cx;
                let r2 = dx * dx + dy * dy;
                if r2 < r2_max {
                    f(col, dx, dy, r2, pix);
                }
            }
        }
    }
}

/// The sums over the disc, by the fastest implementation this CPU has.
pub fn accumulate(disc: &Disc, table: &FrameTable) -> [f64; NSUMS] {
    #[cfg(target_arch = "x86_64")]
    {
        if let Some(s) = crate::kernel_avx2::accumulate(disc, table) {
            return s;
        }
    }
    accumulate_scalar(disc, table)
}

/// The sums in scalar `f64`: for u = [T, 1, gx, gy, tz] (gx, gy = −(T'/r)·(dx, dy), tz = ∂T/∂s)
/// and e = v − b₀ − a₀T, d = v − b₀:
/// `[ΣwTT, ΣwT, ΣwTtz, Σw, Σwtz, Σwtz², Σwgx², Σwgy², ΣwTe, Σwe, Σwgxe, Σwgye, Σwtze, Σwe², Σwd,
/// Σwd²]`.
pub fn accumulate_scalar(disc: &Disc, table: &FrameTable) -> [f64; NSUMS] {
    let mut s = [0.0f64; NSUMS];
    let (a0, b0) = table.model;
    disc.for_each(|_, dx, dy, r2, pix| {
        let (t, q, w, tz) = table.at(r2.sqrt());
        let v = pix as f64;
        let d = v - b0;
        let err = d - a0 * t;
        let (gx, gy) = (q * dx, q * dy);
        let (wt, wz, we, wd) = (w * t, w * tz, w * err, w * d);
        s[0] += wt * t;
        s[1] += wt;
        s[2] += wt * tz;
        s[3] += w;
        s[4] += wz;
        s[5] += wz * tz;
        s[6] += w * gx * gx;
        s[7] += w * gy * gy;
        s[8] += wt * err;
        s[9] += we;
        s[10] += w * gx * err;
        s[11] += w * gy * err;
        s[12] += wz * err;
        s[13] += we * err;
        s[14] += wd;
        s[15] += wd * d;
    });
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit3d::solve;
    use crate::zlut::ZLut;
    use magservo_datasets::beads::{
        render, seeded_rng, zstack, BeadModel, BeadOptics, BeadScene, Sensor,
    };

    /// The bead model and a 100 nm table from -6 µm on a `size`² frame, `knots` of 0.5 px.
    fn fixture(size: usize, knots: usize) -> (BeadModel, ZLut) {
        let model = BeadModel::new(&BeadOptics::default()).unwrap();
        let exact = Sensor {
            noiseless: true,
            bit_depth: 16,
            gain_e_per_dn: 1.0,
            ..Sensor::default()
        };
        let c = size as f64 / 2.0;
        let z: Vec<f64> = (0..12).map(|i| -6e-6 + i as f64 * 100e-9).collect();
        let stack = zstack(&model, &exact, size, c, c, &z, &mut seeded_rng(0));
        let lut = ZLut::from_stack(&stack, &z, c, c, knots, 0.5).unwrap();
        (model, lut)
    }

    /// The vector kernel (where this CPU has it) and the scalar reference give the same step:
    /// single precision within rows costs < 1e-5 px and < 0.01 nm.
    #[test]
    fn vector_and_scalar_sums_agree() {
        let (model, lut) = fixture(96, 81);
        let scene = BeadScene {
            beads: vec![(48.3, 47.6, -5.43e-6)],
        };
        // Shot noise, and a centre near the frame's right edge (the vector kernel's copy path).
        let f = render(
            &model,
            &Sensor::default(),
            96,
            96,
            &scene,
            0,
            0.0,
            &mut seeded_rng(4),
        );
        for (cx, cy, fit) in [
            (48.33, 47.58, Some((9000.0, 1000.0))),
            (48.0, 48.0, None),
            (55.5, 47.5, Some((9000.0, 1000.0))),
        ] {
            let table = lut.frame_table(-5.44e-6, fit).unwrap();
            let disc = Disc::new(&f, cx, cy, table.r_max_px).unwrap();
            let (v, s) = (accumulate(&disc, &table), accumulate_scalar(&disc, &table));
            for k in 0..NSUMS {
                let scale = s[k].abs().max(1e-3 * s[3].abs());
                assert!(
                    (v[k] - s[k]).abs() < 1e-4 * scale,
                    "sum {k}: {} vs {}",
                    v[k],
                    s[k]
                );
            }
            let (a, b) = (solve(&v, &table).unwrap(), solve(&s, &table).unwrap());
            assert!(
                (a.dx - b.dx).abs() < 1e-5 && (a.dy - b.dy).abs() < 1e-5,
                "{a:?} {b:?}"
            );
            assert!((a.dz_m - b.dz_m).abs() < 1e-11, "{a:?} {b:?}");
        }
    }

    /// The normal matrix's couplings between the even columns (T, 1, ∂T/∂z) and the position
    /// columns, and between x and y, vanish by the disc's symmetry: what the block solve of
    /// [`crate::fit3d`] leaves out is below 1e-4 of the diagonal (measured ≤ 7e-5 at sub-pixel
    /// centres, 1e-17 at whole and half pixels).
    #[test]
    fn position_columns_decouple() {
        let (model, lut) = fixture(128, 121);
        let scene = BeadScene {
            beads: vec![(64.3, 63.8, -5.43e-6)],
        };
        let f = render(
            &model,
            &Sensor::default(),
            128,
            128,
            &scene,
            0,
            0.0,
            &mut seeded_rng(4),
        );
        let table = lut.frame_table(-5.43e-6, Some((9000.0, 1000.0))).unwrap();
        for (cx, cy) in [(64.3, 63.8), (64.13, 63.71), (64.5, 63.5)] {
            let disc = Disc::new(&f, cx, cy, table.r_max_px).unwrap();
            // Full 5×5 normal matrix of u = [T, 1, gx, gy, tz], directly.
            let mut g = [[0.0f64; 5]; 5];
            disc.for_each(|_, dx, dy, r2, _| {
                let (t, q, w, tz) = table.at(r2.sqrt());
                let u5 = [t, 1.0, q * dx, q * dy, tz];
                for a in 0..5 {
                    for b in 0..5 {
                        g[a][b] += w * u5[a] * u5[b];
                    }
                }
            });
            for (a, b) in [(0, 2), (0, 3), (1, 2), (1, 3), (4, 2), (4, 3), (2, 3)] {
                let c = g[a][b] / (g[a][a] * g[b][b]).sqrt();
                assert!(c.abs() < 1e-4, "({cx}, {cy}) coupling {a}{b}: {c:e}");
            }
        }
    }
}
