//! Colour tracking of dyed spheres (002 III.A, Fig. 5): RGB → HSV, a per-robot threshold
//! range (hue wraps through 0°), 8-connected components of the pixels inside it, and the
//! largest component's centroid as the robot's image position. A robot is lost when no
//! component reaches the minimum area.
//!
//! The components are found run by run (each row's runs of inside pixels joined to the
//! overlapping runs of the row above through a union–find), so no mask image is stored and
//! the cost is one HSV test per pixel of the searched region. A search region (ROI) around
//! the predicted position makes that a small fraction of the frame.
//!
//! Positions follow the crate's convention: the centre of pixel (row 0, col 0) is
//! (x, y) = (0, 0), x the column and y the row (OpenCV's).

use magservo_core::{CameraImage, Pixels};

use crate::VisionError;

/// A colour in HSV: hue in degrees [0, 360), saturation and value in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hsv {
    /// Hue, degrees in [0, 360); 0 for a grey.
    pub h_deg: f64,
    /// Saturation (max − min)/max in [0, 1]; 0 for black.
    pub s: f64,
    /// Value max/255 in [0, 1].
    pub v: f64,
}

/// The hexcone HSV of an 8-bit RGB triple (the definition OpenCV's `cvtColor` uses, with H in
/// degrees rather than OpenCV's H/2 for 8-bit images).
pub fn rgb_to_hsv([r, g, b]: [u8; 3]) -> Hsv {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let v = f64::from(max) / 255.0;
    if max == 0 {
        return Hsv {
            h_deg: 0.0,
            s: 0.0,
            v,
        };
    }
    let d = f64::from(max - min);
    let s = d / f64::from(max);
    if max == min {
        return Hsv { h_deg: 0.0, s, v };
    }
    let top = max;
    let (r, g, b) = (f64::from(r), f64::from(g), f64::from(b));
    let h = if f64::from(top) == r {
        60.0 * (g - b) / d
    } else if f64::from(top) == g {
        120.0 + 60.0 * (b - r) / d
    } else {
        240.0 + 60.0 * (r - g) / d
    };
    Hsv {
        h_deg: if h < 0.0 { h + 360.0 } else { h },
        s,
        v,
    }
}

/// The HSV box of one robot's dye: hue from `hue_deg[0]` to `hue_deg[1]` (through 0° when the
/// first is larger: 340..20 is red), saturation and value each an inclusive range in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HsvRange {
    /// Hue range, degrees, each in [0, 360]; wraps through 0° when `[0] > [1]`.
    pub hue_deg: [f64; 2],
    /// Saturation range, inclusive, in [0, 1].
    pub sat: [f64; 2],
    /// Value range, inclusive, in [0, 1].
    pub val: [f64; 2],
}

impl HsvRange {
    /// A range, checked: finite hues in [0, 360], saturation and value ranges in [0, 1] with
    /// low ≤ high.
    pub fn new(hue_deg: [f64; 2], sat: [f64; 2], val: [f64; 2]) -> Result<Self, VisionError> {
        let bad = |what: &str, r: [f64; 2], hi: f64| {
            VisionError::BadColour(format!(
                "{what} {}:{} must be finite, within 0..{hi}{}",
                r[0],
                r[1],
                if hi == 1.0 { ", low <= high" } else { "" }
            ))
        };
        let within =
            |r: [f64; 2], hi: f64| r.iter().all(|v| v.is_finite() && (0.0..=hi).contains(v));
        if !within(hue_deg, 360.0) {
            return Err(bad("hue (degrees)", hue_deg, 360.0));
        }
        for (what, r) in [("saturation", sat), ("value", val)] {
            if !within(r, 1.0) || r[0] > r[1] {
                return Err(bad(what, r, 1.0));
            }
        }
        Ok(Self { hue_deg, sat, val })
    }

    /// Whether `c` is inside: saturation and value in their ranges, and the hue between the
    /// two bounds, going up from the first (through 360° = 0° when the first is larger).
    pub fn contains(&self, c: Hsv) -> bool {
        self.contains_hue(c.h_deg)
            && (self.sat[0]..=self.sat[1]).contains(&c.s)
            && (self.val[0]..=self.val[1]).contains(&c.v)
    }

    /// Whether the hue `h_deg` is between the two bounds, going up from the first.
    pub fn contains_hue(&self, h_deg: f64) -> bool {
        let [h0, h1] = self.hue_deg;
        if h0 <= h1 {
            (h0..=h1).contains(&h_deg)
        } else {
            h_deg >= h0 || h_deg <= h1
        }
    }
}

/// An [`HsvRange`] prepared for testing pixels: saturation and value depend only on a pixel's
/// largest and smallest channel, so their test is one look-up in a 256×256 bit table built
/// once; the hue is computed only for the pixels that pass it. The result is exactly
/// `range.contains(rgb_to_hsv(rgb))`.
#[derive(Clone)]
pub struct ColourClass {
    range: HsvRange,
    /// Bit `max * 256 + min`: saturation and value of such a pixel are in the range.
    sv: Box<[u64; 1024]>,
}

impl std::fmt::Debug for ColourClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ColourClass")
            .field("range", &self.range)
            .finish()
    }
}

impl ColourClass {
    /// Prepare `range` (a 8 KiB table).
    pub fn new(range: HsvRange) -> Self {
        let mut sv = Box::new([0u64; 1024]);
        for max in 0..=255u8 {
            for min in 0..=max {
                // Any pixel with these extremes has this S and V (the hue plays no part).
                let c = rgb_to_hsv([max, min, min]);
                let ok = (range.sat[0]..=range.sat[1]).contains(&c.s)
                    && (range.val[0]..=range.val[1]).contains(&c.v);
                if ok {
                    let i = usize::from(max) * 256 + usize::from(min);
                    sv[i / 64] |= 1 << (i % 64);
                }
            }
        }
        Self { range, sv }
    }

    /// The range it tests.
    pub fn range(&self) -> &HsvRange {
        &self.range
    }

    /// Whether the pixel `rgb` is inside the range.
    #[inline]
    pub fn contains_rgb(&self, rgb: [u8; 3]) -> bool {
        let [r, g, b] = rgb;
        let max = r.max(g).max(b);
        let min = r.min(g).min(b);
        let i = usize::from(max) * 256 + usize::from(min);
        self.sv[i / 64] >> (i % 64) & 1 == 1 && self.range.contains(rgb_to_hsv(rgb))
    }
}

/// A rectangle of pixels: columns `x0..x0 + width`, rows `y0..y0 + height`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelRect {
    /// First column.
    pub x0: usize,
    /// First row.
    pub y0: usize,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

impl PixelRect {
    /// The rectangle of `width`×`height` pixels centred on (x, y) px, clipped to a frame of
    /// `frame_w`×`frame_h`; `None` when nothing of it is inside.
    pub fn around(
        x: f64,
        y: f64,
        width: usize,
        height: usize,
        frame_w: usize,
        frame_h: usize,
    ) -> Option<Self> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let span = |c: f64, n: usize, limit: usize| -> Option<(usize, usize)> {
            let lo = (c - n as f64 / 2.0).round();
            let hi = lo + n as f64;
            let lo = lo.max(0.0);
            let hi = hi.min(limit as f64);
            (hi > lo).then_some((lo as usize, (hi - lo) as usize))
        };
        let (x0, w) = span(x, width, frame_w)?;
        let (y0, h) = span(y, height, frame_h)?;
        Some(Self {
            x0,
            y0,
            width: w,
            height: h,
        })
    }
}

/// One 8-connected component of the pixels inside a range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    /// Pixels in the component.
    pub area_px: usize,
    /// Centroid column, px.
    pub x_px: f64,
    /// Centroid row, px.
    pub y_px: f64,
    /// Bounding box, inclusive: first and last column, first and last row.
    pub bbox: [usize; 4],
}

/// A run of inside pixels on one row: columns `c0..=c1`, and its component label.
#[derive(Debug, Clone, Copy)]
struct Run {
    c0: usize,
    c1: usize,
    label: usize,
}

/// Per-component sums while labelling.
#[derive(Debug, Clone, Copy)]
struct Acc {
    n: usize,
    sx: f64,
    sy: f64,
    bbox: [usize; 4],
}

fn find(parent: &mut [usize], mut i: usize) -> usize {
    while parent[i] != i {
        parent[i] = parent[parent[i]];
        i = parent[i];
    }
    i
}

/// Every 8-connected component of the pixels of `image` (RGB-8) whose HSV is inside the
/// colour class, within `roi` (the whole frame when `None`), largest first (ties: the one
/// found first).
pub fn blobs(
    image: &CameraImage,
    class: &ColourClass,
    roi: Option<PixelRect>,
) -> Result<Vec<Blob>, VisionError> {
    let Pixels::Rgb8(px) = &image.pixels else {
        return Err(VisionError::BadColour(
            "colour tracking needs an RGB-8 image, not a mono one".into(),
        ));
    };
    let r = roi.unwrap_or(PixelRect {
        x0: 0,
        y0: 0,
        width: image.width,
        height: image.height,
    });
    if r.x0 + r.width > image.width || r.y0 + r.height > image.height {
        return Err(VisionError::BadColour(format!(
            "search region {}x{} at ({}, {}) leaves the {}x{} image",
            r.width, r.height, r.x0, r.y0, image.width, image.height
        )));
    }
    let w = image.width;
    Ok(components(r, |row, col| {
        let i = 3 * (row * w + col);
        class.contains_rgb([px[i], px[i + 1], px[i + 2]])
    }))
}

/// Every 8-connected component of the pixels of the rectangle `r` where `inside(row, col)`
/// holds, largest first (ties: the one found first); positions in `r`'s coordinates.
fn components(r: PixelRect, mut inside: impl FnMut(usize, usize) -> bool) -> Vec<Blob> {
    let mut parent: Vec<usize> = Vec::new();
    let mut acc: Vec<Acc> = Vec::new();
    let mut above: Vec<Run> = Vec::new();
    let mut here: Vec<Run> = Vec::new();
    for row in r.y0..r.y0 + r.height {
        here.clear();
        let mut col = r.x0;
        let end = r.x0 + r.width;
        while col < end {
            if !inside(row, col) {
                col += 1;
                continue;
            }
            let c0 = col;
            while col + 1 < end && inside(row, col + 1) {
                col += 1;
            }
            let c1 = col;
            col += 1;
            // Join every run of the row above that touches this one, diagonals included.
            let mut label: Option<usize> = None;
            for a in above.iter().filter(|a| a.c1 + 1 >= c0 && a.c0 <= c1 + 1) {
                let ra = find(&mut parent, a.label);
                match label {
                    None => label = Some(ra),
                    Some(l) => {
                        let rl = find(&mut parent, l);
                        if rl != ra {
                            let (keep, gone) = (rl.min(ra), rl.max(ra));
                            parent[gone] = keep;
                            let g = acc[gone];
                            let k = &mut acc[keep];
                            k.n += g.n;
                            k.sx += g.sx;
                            k.sy += g.sy;
                            k.bbox = [
                                k.bbox[0].min(g.bbox[0]),
                                k.bbox[1].max(g.bbox[1]),
                                k.bbox[2].min(g.bbox[2]),
                                k.bbox[3].max(g.bbox[3]),
                            ];
                            label = Some(keep);
                        }
                    }
                }
            }
            let label = match label {
                Some(l) => find(&mut parent, l),
                None => {
                    parent.push(parent.len());
                    acc.push(Acc {
                        n: 0,
                        sx: 0.0,
                        sy: 0.0,
                        bbox: [c0, c1, row, row],
                    });
                    parent.len() - 1
                }
            };
            let n = c1 - c0 + 1;
            let a = &mut acc[label];
            a.n += n;
            // Σ columns c0..=c1 = n (c0 + c1)/2.
            a.sx += n as f64 * (c0 + c1) as f64 / 2.0;
            a.sy += (n * row) as f64;
            a.bbox = [
                a.bbox[0].min(c0),
                a.bbox[1].max(c1),
                a.bbox[2].min(row),
                a.bbox[3].max(row),
            ];
            here.push(Run { c0, c1, label });
        }
        std::mem::swap(&mut above, &mut here);
    }
    let mut out: Vec<Blob> = (0..parent.len())
        .filter(|&i| parent[i] == i)
        .map(|i| {
            let a = acc[i];
            Blob {
                area_px: a.n,
                x_px: a.sx / a.n as f64,
                y_px: a.sy / a.n as f64,
                bbox: a.bbox,
            }
        })
        .collect();
    out.sort_by_key(|b| std::cmp::Reverse(b.area_px));
    out
}

/// An RGB-8 image's pixels and size.
#[derive(Clone, Copy)]
struct Rgb8<'a> {
    px: &'a [u8],
    w: usize,
    h: usize,
}

impl Rgb8<'_> {
    /// The pixel at column `c`, row `r`.
    fn at(&self, c: usize, r: usize) -> [u8; 3] {
        let i = 3 * (r * self.w + c);
        [self.px[i], self.px[i + 1], self.px[i + 2]]
    }
}

/// Whether `c` is background next to `class`'s blobs: below the class's saturation and
/// either grey (saturation < 0.1) or of the class's hue (the dye mixed with the background
/// at the silhouette).
fn on_background(class: &ColourClass, c: Hsv) -> bool {
    c.s < class.range().sat[0] && (c.s < 0.1 || class.range().contains_hue(c.h_deg))
}

/// The RGB-8 pixels of `image`, checked to hold `blob`'s box.
fn rgb_around<'a>(image: &'a CameraImage, blob: &Blob) -> Result<Rgb8<'a>, VisionError> {
    let Pixels::Rgb8(px) = &image.pixels else {
        return Err(VisionError::BadColour(
            "colour tracking needs an RGB-8 image, not a mono one".into(),
        ));
    };
    let (w, h) = (image.width, image.height);
    let [c0, c1, r0, r1] = blob.bbox;
    if c1 >= w || r1 >= h || c0 > c1 || r0 > r1 {
        return Err(VisionError::BadColour(format!(
            "blob box {:?} leaves the {w}x{h} image",
            blob.bbox
        )));
    }
    Ok(Rgb8 { px, w, h })
}

/// The outline of `blob` where it borders the background: the midpoints of the cracks
/// between the class's pixels in the blob's box and the background pixels outside it, those
/// 4-connected to the box's surroundings (so the holes a specular highlight leaves inside are
/// not outline). A background pixel is below the class's saturation and either grey
/// (saturation < 0.1) or of the class's hue (the dye mixed with the background at the
/// silhouette). Cracks against other pixels (another robot, or pixels mixed with it) are left
/// out: there the edge is the other robot's silhouette, not this one's. Points in px, centre
/// of pixel (0, 0) at (0, 0).
pub fn outline_on_background(
    image: &CameraImage,
    class: &ColourClass,
    blob: &Blob,
) -> Result<Vec<[f64; 2]>, VisionError> {
    let img = rgb_around(image, blob)?;
    let (w, h) = (img.w, img.h);
    let [c0, c1, r0, r1] = blob.bbox;
    // The box grown by one pixel (clipped to the image).
    let (x0, x1, y0, y1) = (
        c0.saturating_sub(1),
        (c1 + 1).min(w - 1),
        r0.saturating_sub(1),
        (r1 + 1).min(h - 1),
    );
    let (rw, rh) = (x1 - x0 + 1, y1 - y0 + 1);
    let rgb = |c: usize, r: usize| img.at(c, r);
    let inside: Vec<bool> = (0..rw * rh)
        .map(|i| class.contains_rgb(rgb(x0 + i % rw, y0 + i / rw)))
        .collect();
    // The outside: non-class pixels reached from the grown box's rim, 4-connected.
    let mut outside = vec![false; rw * rh];
    let mut stack: Vec<usize> = (0..rw * rh)
        .filter(|&i| {
            let (c, r) = (i % rw, i / rw);
            (c == 0 || r == 0 || c + 1 == rw || r + 1 == rh) && !inside[i]
        })
        .collect();
    for &i in &stack {
        outside[i] = true;
    }
    while let Some(i) = stack.pop() {
        let (c, r) = (i % rw, i / rw);
        let mut visit = |j: usize| {
            if !inside[j] && !outside[j] {
                outside[j] = true;
                stack.push(j);
            }
        };
        if c > 0 {
            visit(i - 1);
        }
        if c + 1 < rw {
            visit(i + 1);
        }
        if r > 0 {
            visit(i - rw);
        }
        if r + 1 < rh {
            visit(i + rw);
        }
    }
    let background = |c: Hsv| on_background(class, c);
    let mut out = Vec::new();
    for r in 0..rh {
        for c in 0..rw {
            if !inside[r * rw + c] {
                continue;
            }
            for (dc, dr) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nc, nr) = (c as i64 + dc, r as i64 + dr);
                if nc < 0 || nr < 0 || nc >= rw as i64 || nr >= rh as i64 {
                    continue;
                }
                let (nc, nr) = (nc as usize, nr as usize);
                if outside[nr * rw + nc] && background(rgb_to_hsv(rgb(x0 + nc, y0 + nr))) {
                    out.push([
                        (x0 + c) as f64 + 0.5 * dc as f64,
                        (y0 + r) as f64 + 0.5 * dr as f64,
                    ]);
                }
            }
        }
    }
    Ok(out)
}

/// The outline of `blob` against the background to a fraction of a pixel, from each edge
/// pixel's coverage rather than the threshold. A pixel the silhouette's edge crosses holds
/// the dye's colour S and the background's B mixed in proportion to the share α of it the
/// silhouette covers, p = αS + (1 − α)B, so α = (p − B)·(S − B)/|S − B|² whatever the
/// shading, while whether the threshold keeps the pixel depends on how bright the dye is
/// there (on a shaded side only nearly covered pixels pass, on a lit side half covered ones
/// do, which moves a thresholded outline and centroid towards the light).
///
/// Per row whose outermost pixel of the class on the left or right lies where the edge's
/// normal is within 45° of the row (seen from the blob's centroid), and likewise per column
/// for the top and bottom: B is the mean of the pixels three and four outside the outermost
/// one (pixel 0), S the pixel one inside it, and the edge lies Σα from the outer side of pixel
/// 0, summed over pixels 0 to 2. Where pixel 0 is less than half covered, pixel −1 may not be
/// whole: S is then pixel −2 and the sum runs from pixel −1. For a straight edge the sum of a
/// strip's coverages is exactly the edge's distance at the strip's centre line; the
/// outline's curvature biases every side alike (the radius, not the centre). S taken next to
/// the edge keeps the shading's change towards the limb small: with S two pixels in, a
/// 9 px sphere's centre came out 0.04 px away from the light, with S one pixel in 0.01 px
/// (the test). A strip is left out where pixels −2 to 4 are not class, class, any, and
/// non-class thrice in that order, B is not the background ([`outline_on_background`]'s
/// test), or S − B is under 20 DN: the other robot, a highlight or the image's border there.
/// Points in px, centre of pixel (0, 0) at (0, 0).
pub fn subpixel_outline(
    image: &CameraImage,
    class: &ColourClass,
    blob: &Blob,
) -> Result<Vec<[f64; 2]>, VisionError> {
    let img = rgb_around(image, blob)?;
    let (w, h) = (img.w, img.h);
    let [c0, c1, r0, r1] = blob.bbox;
    let background = |c: Hsv| on_background(class, c);
    let rgb = |c: usize, r: usize| img.at(c, r);
    let f = |p: [u8; 3]| p.map(f64::from);
    // The class's pixels in the box grown by the strips' reach (4 px), classified once.
    let (gx0, gy0) = (c0.saturating_sub(4), r0.saturating_sub(4));
    let (gx1, gy1) = ((c1 + 4).min(w - 1), (r1 + 4).min(h - 1));
    let gw = gx1 - gx0 + 1;
    let mask: Vec<bool> = (gy0..=gy1)
        .flat_map(|r| (gx0..=gx1).map(move |c| (c, r)))
        .map(|(c, r)| class.contains_rgb(rgb(c, r)))
        .collect();
    let held = |c: usize, r: usize| mask[(r - gy0) * gw + (c - gx0)];
    // The edge along one strip: `at(k)` is the pixel (column, row) k steps outwards from the
    // outermost class pixel (k from −2 to 4, all inside the image); returns the edge's offset
    // outwards from that pixel's centre, px.
    let edge = |at: &dyn Fn(i64) -> (usize, usize)| -> Option<f64> {
        let inside = |k: i64| {
            let (c, r) = at(k);
            held(c, r)
        };
        if !(inside(-2) && inside(-1) && !inside(1) && !inside(2) && !inside(3) && !inside(4)) {
            return None;
        }
        let px = |k: i64| {
            let (c, r) = at(k);
            rgb(c, r)
        };
        let (b3, b4) = (px(3), px(4));
        if !background(rgb_to_hsv(b3)) || !background(rgb_to_hsv(b4)) {
            return None;
        }
        let b: [f64; 3] = std::array::from_fn(|i| (f64::from(b3[i]) + f64::from(b4[i])) / 2.0);
        // Coverage of pixel k against the dye's colour `s`; `None` where the pixel is not a
        // mix of the two: further from the line through B and S than max(12 DN, |S − B|/10)
        // (a third colour there, the other robot's or a highlight's).
        let alpha = |k: i64, s: [f64; 3]| -> Option<f64> {
            let d = [s[0] - b[0], s[1] - b[1], s[2] - b[2]];
            let dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            if dd < 400.0 {
                return None;
            }
            let p = f(px(k));
            let q = [p[0] - b[0], p[1] - b[1], p[2] - b[2]];
            let along = q[0] * d[0] + q[1] * d[1] + q[2] * d[2];
            let off2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] - along * along / dd;
            (off2 <= (dd / 100.0).max(144.0)).then_some(along / dd)
        };
        // S from pixel −1, the nearest to the edge that is surely covered: pixel 0 is at
        // least half covered, so the edge lies beyond its centre, and within 45° of the
        // strip that puts all of pixel −1 inside. Where pixel 0 holds less than half, S from
        // pixel −2 and the sum from pixel −1.
        let s1 = f(px(-1));
        let a0 = alpha(0, s1)?;
        if a0 >= 0.5 {
            Some(a0 + alpha(1, s1)? + alpha(2, s1)? - 0.5)
        } else {
            let s2 = f(px(-2));
            let mut cover = 0.0;
            for k in -1..=2 {
                cover += alpha(k, s2)?;
            }
            Some(cover - 1.5)
        }
    };
    // Rows (left and right edges), then columns (top and bottom): per line its outermost
    // class pixels, each strip running outwards along the line. `pixel(line, a)` is the
    // (column, row) at position `a` along `line`.
    let mut out = Vec::new();
    for columns in [false, true] {
        let pixel = |line: usize, a: usize| if columns { (line, a) } else { (a, line) };
        let ((l0, l1), (a0, a1), n, centre_l, centre_a) = if columns {
            ((c0, c1), (r0, r1), h, blob.x_px, blob.y_px)
        } else {
            ((r0, r1), (c0, c1), w, blob.y_px, blob.x_px)
        };
        for l in l0..=l1 {
            let line: Vec<bool> = (a0..=a1)
                .map(|a| {
                    let (c, r) = pixel(l, a);
                    held(c, r)
                })
                .collect();
            let (Some(first), Some(last)) =
                (line.iter().position(|&x| x), line.iter().rposition(|&x| x))
            else {
                continue;
            };
            let across = (l as f64 - centre_l).abs();
            for (ae, dir) in [(a0 + first, -1i64), (a0 + last, 1)] {
                let reach = |k: i64| (ae as i64 + dir * k).clamp(0, n as i64 - 1) as usize;
                let lo = ae as i64 + dir * -2;
                let hi = ae as i64 + dir * 4;
                let off = (ae as f64 - centre_a).abs();
                // Within 45° of the line; a diagonal pixel is the rows' (no point twice).
                let steep = if columns { off <= across } else { off < across };
                if lo.min(hi) < 0 || lo.max(hi) >= n as i64 || steep {
                    continue;
                }
                if let Some(e) = edge(&|k| pixel(l, reach(k))) {
                    let along = ae as f64 + dir as f64 * e;
                    out.push(if columns {
                        [l as f64, along]
                    } else {
                        [along, l as f64]
                    });
                }
            }
        }
    }
    Ok(out)
}

/// The largest component ([`blobs`]) if it has at least `min_area_px` pixels; `None`: the
/// robot is lost in this image (no pixel of its colour, or only specks).
pub fn largest_blob(
    image: &CameraImage,
    class: &ColourClass,
    roi: Option<PixelRect>,
    min_area_px: usize,
) -> Result<Option<Blob>, VisionError> {
    Ok(blobs(image, class, roi)?
        .into_iter()
        .next()
        .filter(|b| b.area_px >= min_area_px.max(1)))
}

/// [`largest_blob`] over the whole frame, coarse to fine: the pixels of every `step`-th row
/// and column are classified first (a 1/step² subsample), then every coarse component's box,
/// scaled back and grown by 2·`step` on each side, is labelled at full resolution and the
/// largest full-resolution blob is returned. A blob that holds a `step`×`step` square always
/// has a coarse sample and so is found whole, if it is compact (a blob joined only through
/// parts thinner than `step` may be seen as pieces); with `step` = 1 this is [`largest_blob`].
/// Ties between equal areas go to the coarse component found first.
pub fn largest_blob_coarse(
    image: &CameraImage,
    class: &ColourClass,
    step: usize,
    min_area_px: usize,
) -> Result<Option<Blob>, VisionError> {
    Ok(coarse_search(image, &[class], step, min_area_px)?
        .pop()
        .flatten())
}

/// [`largest_blob_coarse`] for every class at once: the subsample is read once and each of
/// its pixels tested against every class (one coarse pass for all the robots of a frame; more
/// than eight classes are searched one by one).
pub fn largest_blobs_coarse(
    image: &CameraImage,
    classes: &[ColourClass],
    step: usize,
    min_area_px: usize,
) -> Result<Vec<Option<Blob>>, VisionError> {
    let refs: Vec<&ColourClass> = classes.iter().collect();
    coarse_search(image, &refs, step, min_area_px)
}

fn coarse_search(
    image: &CameraImage,
    classes: &[&ColourClass],
    step: usize,
    min_area_px: usize,
) -> Result<Vec<Option<Blob>>, VisionError> {
    let step = step.max(1);
    if step == 1 || classes.len() > 8 {
        return classes
            .iter()
            .map(|c| largest_blob(image, c, None, min_area_px))
            .collect();
    }
    let Pixels::Rgb8(px) = &image.pixels else {
        return Err(VisionError::BadColour(
            "colour tracking needs an RGB-8 image, got a mono one".into(),
        ));
    };
    let (w, h) = (image.width, image.height);
    let (cw, ch) = (w.div_ceil(step), h.div_ceil(step));
    // Bit j of a coarse pixel: class j holds it. A pixel no class's saturation and value
    // admit (most of the frame: the background) is rejected by one look-up in their union.
    let mut any_sv = [0u64; 1024];
    for c in classes {
        for (a, b) in any_sv.iter_mut().zip(c.sv.iter()) {
            *a |= b;
        }
    }
    let mut mask = vec![0u8; cw * ch];
    for (cr, row) in (0..h).step_by(step).enumerate() {
        let line = &px[3 * row * w..3 * (row + 1) * w];
        let out = &mut mask[cr * cw..(cr + 1) * cw];
        for (m, col) in out.iter_mut().zip((0..w).step_by(step)) {
            let [r, g, b] = [line[3 * col], line[3 * col + 1], line[3 * col + 2]];
            let i = usize::from(r.max(g).max(b)) * 256 + usize::from(r.min(g).min(b));
            if any_sv[i / 64] >> (i % 64) & 1 == 0 {
                continue;
            }
            for (j, c) in classes.iter().enumerate() {
                if c.contains_rgb([r, g, b]) {
                    *m |= 1 << j;
                }
            }
        }
    }
    let whole = PixelRect {
        x0: 0,
        y0: 0,
        width: cw,
        height: ch,
    };
    let mut found = Vec::with_capacity(classes.len());
    for (j, class) in classes.iter().enumerate() {
        let mut best: Option<Blob> = None;
        for c in components(whole, |r, col| mask[r * cw + col] >> j & 1 == 1) {
            let [c0, c1, r0, r1] = c.bbox;
            let grow = 2 * step;
            let x0 = (c0 * step).saturating_sub(grow);
            let y0 = (r0 * step).saturating_sub(grow);
            let x1 = ((c1 + 1) * step + grow).min(w);
            let y1 = ((r1 + 1) * step + grow).min(h);
            let roi = PixelRect {
                x0,
                y0,
                width: x1 - x0,
                height: y1 - y0,
            };
            if let Some(b) = largest_blob(image, class, Some(roi), min_area_px)? {
                if best.is_none_or(|x| b.area_px > x.area_px) {
                    best = Some(b);
                }
            }
        }
        found.push(best);
    }
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, paint: impl Fn(usize, usize) -> [u8; 3]) -> CameraImage {
        let mut px = Vec::with_capacity(3 * w * h);
        for row in 0..h {
            for col in 0..w {
                px.extend(paint(row, col));
            }
        }
        CameraImage {
            width: w,
            height: h,
            pixels: Pixels::Rgb8(px),
        }
    }

    #[test]
    fn hsv_of_the_primaries_greys_and_a_mix() {
        let h = |c| rgb_to_hsv(c);
        assert_eq!(
            h([255, 0, 0]),
            Hsv {
                h_deg: 0.0,
                s: 1.0,
                v: 1.0
            }
        );
        assert_eq!(h([0, 255, 0]).h_deg, 120.0);
        assert_eq!(h([0, 0, 255]).h_deg, 240.0);
        assert_eq!(h([255, 0, 255]).h_deg, 300.0);
        assert_eq!(
            h([0, 0, 0]),
            Hsv {
                h_deg: 0.0,
                s: 0.0,
                v: 0.0
            }
        );
        let g = h([128, 128, 128]);
        assert_eq!((g.h_deg, g.s), (0.0, 0.0));
        assert!((g.v - 128.0 / 255.0).abs() < 1e-15);
        // Orange: max r = 255, min b = 0, g = 128: H = 60·128/255.
        let o = h([255, 128, 0]);
        assert!((o.h_deg - 60.0 * 128.0 / 255.0).abs() < 1e-12);
        // Just below red: b slightly above g gives a hue just under 360.
        assert!(h([255, 0, 3]).h_deg > 359.0);
    }

    #[test]
    fn a_hue_range_with_the_first_bound_larger_wraps_through_zero() {
        let red = HsvRange::new([340.0, 20.0], [0.5, 1.0], [0.2, 1.0]).unwrap();
        let at = |h_deg| Hsv {
            h_deg,
            s: 0.8,
            v: 0.8,
        };
        for h in [340.0, 350.0, 359.9, 0.0, 10.0, 20.0] {
            assert!(red.contains(at(h)), "{h}");
        }
        for h in [21.0, 120.0, 339.0] {
            assert!(!red.contains(at(h)), "{h}");
        }
        let green = HsvRange::new([90.0, 150.0], [0.5, 1.0], [0.2, 1.0]).unwrap();
        assert!(
            green.contains(at(120.0)) && !green.contains(at(0.0)) && !green.contains(at(350.0))
        );
        // Saturation and value bound it too.
        assert!(!red.contains(Hsv { s: 0.4, ..at(0.0) }));
        assert!(!red.contains(Hsv { v: 0.1, ..at(0.0) }));
        // Bad ranges are refused with what is wrong.
        for (h, s, v) in [
            ([f64::NAN, 20.0], [0.0, 1.0], [0.0, 1.0]),
            ([0.0, 361.0], [0.0, 1.0], [0.0, 1.0]),
            ([0.0, 20.0], [0.6, 0.5], [0.0, 1.0]),
            ([0.0, 20.0], [0.0, 1.0], [0.0, 1.5]),
        ] {
            let e = HsvRange::new(h, s, v).unwrap_err().to_string();
            assert!(e.contains("must be finite"), "{e}");
        }
    }

    #[test]
    fn the_coarse_to_fine_search_finds_the_same_largest_blob() {
        // Discs of radius 3..12 px at many sub-pixel positions on a noisy-free background, a
        // decoy of the same colour that is smaller: at steps 2, 4 and 6 the coarse search
        // returns exactly the full-frame answer (same area, same centroid to rounding).
        let red = ColourClass::new(HsvRange::new([340.0, 20.0], [0.5, 1.0], [0.3, 1.0]).unwrap());
        for (i, r) in [3.0, 5.5, 8.0, 12.0].into_iter().enumerate() {
            let (cx, cy) = (37.3 + 11.1 * i as f64, 61.7 - 7.3 * i as f64);
            let img = image(128, 96, |row, col| {
                let (dx, dy) = (col as f64 - cx, row as f64 - cy);
                let (ex, ey) = (col as f64 - 110.0, row as f64 - 12.0);
                if dx * dx + dy * dy <= r * r || ex * ex + ey * ey <= 2.0 {
                    [220, 30, 25]
                } else {
                    [90, 95, 100]
                }
            });
            let want = largest_blob(&img, &red, None, 5).unwrap().unwrap();
            for step in [1, 2, 4, 6] {
                let got = largest_blob_coarse(&img, &red, step, 5).unwrap().unwrap();
                assert_eq!(got.area_px, want.area_px, "r {r} step {step}");
                assert!((got.x_px - want.x_px).abs() < 1e-9 && (got.y_px - want.y_px).abs() < 1e-9);
            }
        }
        // Nothing of the colour: lost at any step.
        let grey = image(32, 32, |_, _| [90, 95, 100]);
        assert_eq!(largest_blob_coarse(&grey, &red, 4, 1).unwrap(), None);
    }

    #[test]
    fn one_coarse_pass_for_several_classes_finds_what_each_search_finds() {
        // A red and a blue disc, a red decoy and a blue pixel speck, and a class that matches
        // nothing: the one-pass search gives each class's own coarse-to-fine answer.
        let range =
            |h: [f64; 2]| ColourClass::new(HsvRange::new(h, [0.5, 1.0], [0.3, 1.0]).unwrap());
        let classes = [
            range([340.0, 20.0]),
            range([200.0, 250.0]),
            range([90.0, 150.0]),
        ];
        let img = image(160, 120, |row, col| {
            let d2 = |x: f64, y: f64| (col as f64 - x).powi(2) + (row as f64 - y).powi(2);
            if d2(40.3, 50.6) <= 64.0 || d2(140.0, 100.0) <= 4.0 {
                [220, 30, 25]
            } else if d2(90.7, 30.2) <= 36.0 || d2(10.0, 110.0) <= 0.5 {
                [30, 60, 210]
            } else {
                [90, 95, 100]
            }
        });
        for step in [1, 2, 4] {
            let all = largest_blobs_coarse(&img, &classes, step, 1).unwrap();
            let each: Vec<Option<Blob>> = classes
                .iter()
                .map(|c| largest_blob_coarse(&img, c, step, 1).unwrap())
                .collect();
            assert_eq!(all, each, "step {step}");
            assert!(all[0].is_some() && all[1].is_some() && all[2].is_none());
            let want = largest_blob(&img, &classes[1], None, 1).unwrap();
            assert_eq!(all[1], want, "step {step}");
        }
    }

    #[test]
    fn the_largest_blob_wins_its_centroid_is_exact_and_diagonals_connect() {
        // A red disc of radius 6 at (20.3, 14.6), a smaller red square, a green disc, and a
        // diagonal chain of red pixels that must form one component.
        let disc = |row: usize, col: usize, cx: f64, cy: f64, r: f64| {
            let (dx, dy) = (col as f64 - cx, row as f64 - cy);
            dx * dx + dy * dy <= r * r
        };
        let img = image(64, 40, |row, col| {
            if disc(row, col, 20.3, 14.6, 6.0) {
                [230, 20, 30]
            } else if (40..44).contains(&col) && (5..9).contains(&row) {
                [250, 10, 10]
            } else if disc(row, col, 45.0, 30.0, 7.0) {
                [20, 220, 40]
            } else if (30..36).contains(&row) && col == row - 25 {
                [240, 0, 0]
            } else {
                [40, 40, 50]
            }
        });
        let red = ColourClass::new(HsvRange::new([340.0, 20.0], [0.5, 1.0], [0.3, 1.0]).unwrap());
        let all = blobs(&img, &red, None).unwrap();
        let (n, sx, sy) = (0..40).flat_map(|r| (0..64).map(move |c| (r, c))).fold(
            (0usize, 0.0, 0.0),
            |(n, sx, sy), (r, c)| {
                if disc(r, c, 20.3, 14.6, 6.0) {
                    (n + 1, sx + c as f64, sy + r as f64)
                } else {
                    (n, sx, sy)
                }
            },
        );
        assert_eq!(all.len(), 3, "{all:?}");
        assert_eq!(all[0].area_px, n);
        assert!((all[0].x_px - sx / n as f64).abs() < 1e-12);
        assert!((all[0].y_px - sy / n as f64).abs() < 1e-12);
        assert_eq!(all[1].area_px, 16);
        assert_eq!(all[1].bbox, [40, 43, 5, 8]);
        // The diagonal chain: six pixels joined only at their corners.
        assert_eq!(all[2].area_px, 6);
        assert_eq!(all[2].bbox, [5, 10, 30, 35]);
        // Green is found by its own range; a region around it sees only it.
        let green = ColourClass::new(HsvRange::new([90.0, 150.0], [0.5, 1.0], [0.3, 1.0]).unwrap());
        let g = largest_blob(&img, &green, None, 10).unwrap().unwrap();
        assert!((g.x_px - 45.0).abs() < 1e-9 && (g.y_px - 30.0).abs() < 1e-9);
        let roi = PixelRect::around(20.0, 15.0, 20, 20, 64, 40).unwrap();
        let b = largest_blob(&img, &red, Some(roi), 10).unwrap().unwrap();
        assert_eq!(b.area_px, n);
        // Lost: no pixel of the colour, or only a speck below the minimum area.
        let blue = ColourClass::new(HsvRange::new([200.0, 260.0], [0.5, 1.0], [0.3, 1.0]).unwrap());
        assert_eq!(largest_blob(&img, &blue, None, 1).unwrap(), None);
        let speck = PixelRect {
            x0: 4,
            y0: 29,
            width: 4,
            height: 4,
        };
        assert_eq!(largest_blob(&img, &red, Some(speck), 5).unwrap(), None);
    }

    #[test]
    fn the_prepared_class_agrees_with_the_hsv_test_on_every_grey_level_and_a_colour_sweep() {
        let ranges = [
            HsvRange::new([340.0, 20.0], [0.5, 1.0], [0.3, 1.0]).unwrap(),
            HsvRange::new([90.0, 150.0], [0.25, 0.75], [0.2, 0.9]).unwrap(),
            HsvRange::new([0.0, 360.0], [0.0, 0.0], [0.0, 1.0]).unwrap(),
        ];
        for range in ranges {
            let class = ColourClass::new(range);
            for r in (0..=255u8).step_by(3) {
                for g in (0..=255u8).step_by(5) {
                    for b in (0..=255u8).step_by(7) {
                        let c = [r, g, b];
                        assert_eq!(
                            class.contains_rgb(c),
                            range.contains(rgb_to_hsv(c)),
                            "{c:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn u_shapes_merge_and_bad_input_is_refused() {
        // A U: two columns joined at the bottom row; the runs meet only there.
        let img = image(10, 8, |row, col| {
            if (col == 2 || col == 7) && row < 7 || row == 7 && (2..=7).contains(&col) {
                [255, 0, 0]
            } else {
                [0, 0, 0]
            }
        });
        let red = ColourClass::new(HsvRange::new([350.0, 10.0], [0.5, 1.0], [0.5, 1.0]).unwrap());
        let b = blobs(&img, &red, None).unwrap();
        assert_eq!(b.len(), 1, "{b:?}");
        assert_eq!(b[0].area_px, 7 + 7 + 6);
        let mono = CameraImage {
            width: 2,
            height: 1,
            pixels: Pixels::Mono16(vec![0, 0]),
        };
        assert!(blobs(&mono, &red, None).is_err());
        let outside = PixelRect {
            x0: 5,
            y0: 0,
            width: 6,
            height: 8,
        };
        assert!(blobs(&img, &red, Some(outside)).is_err());
        assert_eq!(PixelRect::around(f64::NAN, 0.0, 4, 4, 10, 8), None);
        assert_eq!(PixelRect::around(-50.0, 0.0, 4, 4, 10, 8), None);
        assert_eq!(
            PixelRect::around(9.0, 0.0, 6, 4, 10, 8),
            Some(PixelRect {
                x0: 6,
                y0: 0,
                width: 4,
                height: 2
            })
        );
    }

    #[test]
    fn the_outline_on_the_background_skips_highlight_holes_and_the_occluder() {
        // A red disc of radius 10 px at (30, 30) with a white highlight hole at its centre,
        // a blue disc overlapping its right side, on grey.
        let img = image(64, 64, |row, col| {
            let (x, y) = (col as f64, row as f64);
            let red = (x - 30.0).powi(2) + (y - 30.0).powi(2) <= 100.0;
            let hole = (x - 28.0).powi(2) + (y - 27.0).powi(2) <= 4.0;
            let blue = (x - 42.0).powi(2) + (y - 30.0).powi(2) <= 36.0;
            if blue {
                [30, 60, 220]
            } else if hole {
                [255, 250, 250]
            } else if red {
                [220, 50, 30]
            } else {
                [200, 200, 200]
            }
        });
        let class =
            ColourClass::new(HsvRange::new([340.0, 35.0], [0.45, 1.0], [0.08, 1.0]).unwrap());
        let b = largest_blob(&img, &class, None, 10).unwrap().unwrap();
        let pts = outline_on_background(&img, &class, &b).unwrap();
        assert!(pts.len() > 40, "{}", pts.len());
        for q in &pts {
            let d = ((q[0] - 30.0).powi(2) + (q[1] - 30.0).powi(2)).sqrt();
            // Cracks of the digital disc lie within a pixel of its radius, none at the hole
            // (2 px from the centre) and none against a blue pixel (a crack against one lies
            // within 6.5 px of the blue centre).
            assert!((d - 10.0).abs() < 1.0, "{q:?} at {d}");
            let on_blue = (q[0] - 42.0).powi(2) + (q[1] - 30.0).powi(2) <= 6.5 * 6.5;
            assert!(!on_blue, "{q:?}");
        }
        // Points on both sides of the disc's left half, none beyond the occluder's edge.
        assert!(pts.iter().any(|q| q[0] < 21.0) && pts.iter().any(|q| q[1] < 21.0));
        // The sub-pixel outline of the same (hard-edged) disc: within a pixel of its radius,
        // none against the blue disc or at the hole, and on the left, top and bottom.
        let sub = subpixel_outline(&img, &class, &b).unwrap();
        assert!(sub.len() > 20, "{}", sub.len());
        for q in &sub {
            let d = ((q[0] - 30.0).powi(2) + (q[1] - 30.0).powi(2)).sqrt();
            assert!((d - 10.0).abs() < 1.0, "{q:?} at {d}");
            let on_blue = (q[0] - 42.0).powi(2) + (q[1] - 30.0).powi(2) <= 7.5 * 7.5;
            assert!(!on_blue, "{q:?}");
        }
        assert!(sub.iter().any(|q| q[0] < 21.0) && sub.iter().any(|q| q[1] < 21.0));
        assert!(sub.iter().any(|q| q[1] > 39.0));
    }
}
