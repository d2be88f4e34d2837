//! The bead search on images this project's renderer did not make: exact Lorenz–Mie holograms
//! of a 2.25 µm bead under x-polarised light (`tools/lorenz_mie`, textbook vector spherical
//! harmonics, no objective pupil), whose rings are not radially symmetric (cos 2φ). Three
//! frames of its 200-frame sequence at 10⁴ e⁻ (z 10.3–10.6 µm, the bead within ±4 px of the
//! frame's centre) on which `track`'s search once locked onto a ring 13–14 px off.

use magservo_datasets::tiff_stack::TiffStackSource;
use magservo_vision::register::find_beads;
use magservo_vision::xy::point_asymmetry;

/// The frames' true centres (x, y) px, centre of pixel (0, 0) at (0, 0).
const TRUTH: [(f64, f64); 3] = [
    (63.543479622749764, 60.20567716772849),
    (60.573632751453964, 61.95395439738712),
    (65.06208584030811, 61.27556513957263),
];

fn frames() -> Vec<magservo_core::Frame> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/lorenz_mie_x_polarised.tif");
    TiffStackSource::read_all(&path).expect("the fixture reads")
}

#[test]
fn the_search_finds_a_polarised_holograms_centre_not_a_ring() {
    for (f, &(x, y)) in frames().iter().zip(&TRUTH) {
        // track's whole-frame search (12 px) and larger scales: within the coarse step's
        // 0.2 px (half-pixel asymmetry grid, then 0.01 px mirror refinement), bound 0.5 px.
        for r in [8.0, 12.0, 16.0] {
            let found = find_beads(f, r, 1);
            let (fx, fy) = found[0];
            assert!(
                (fx - x).hypot(fy - y) < 0.5,
                "frame {}, radius {r}: found ({fx:.2}, {fy:.2}), truth ({x:.2}, {y:.2})",
                f.index
            );
        }
    }
}

#[test]
fn the_point_asymmetry_is_least_at_the_centre() {
    // About the true centre the pattern is point-symmetric up to its shot noise; a ring's
    // crest 13 px away, where 1-D profiles are mirror-symmetric too, is not.
    for (f, &(x, y)) in frames().iter().zip(&TRUTH) {
        let at = point_asymmetry(f, x, y, 24, 1).unwrap();
        let off = point_asymmetry(f, x - 13.4, y, 24, 1).unwrap();
        assert!(
            at < 0.1 && off > 0.5,
            "frame {}: {at} at the centre, {off} off",
            f.index
        );
    }
}
