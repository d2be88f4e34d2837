//! The actuation commands end to end: `allocate`, `flux-response`, `flux-hysteresis`.

use clap::Parser;

#[derive(Debug, Parser)]
struct Wrap {
    #[command(subcommand)]
    cmd: Sub,
}

// A test-only parse wrapper: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, clap::Subcommand)]
enum Sub {
    Allocate(magservo::allocate_cmd::AllocateArgs),
    FluxResponse(magservo::flux_cmd::FluxResponseArgs),
    FluxHysteresis(magservo::flux_cmd::FluxHysteresisArgs),
}

fn parse(args: &[&str]) -> Sub {
    Wrap::try_parse_from(std::iter::once("magservo").chain(args.iter().copied()))
        .expect("arguments parse")
        .cmd
}

#[test]
fn allocate_json_reports_currents_force_and_error() {
    crate::common::init();
    let Sub::Allocate(a) = parse(&[
        "allocate",
        "--pos-um",
        "20,-10,30",
        "--force-pn",
        "1,2,-3",
        "--json",
    ]) else {
        unreachable!()
    };
    let out = magservo::allocate_cmd::run(&a).unwrap();
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["method"], "ls-newton");
    let currents: Vec<f64> = serde_json::from_value(v["currents_a"].clone()).unwrap();
    assert_eq!(currents.len(), 6);
    let force: Vec<f64> = serde_json::from_value(v["force_pn"].clone()).unwrap();
    for (got, want) in force.iter().zip([1.0, 2.0, -3.0]) {
        assert!((got - want).abs() < 1e-3, "{force:?}");
    }
    assert!(v["error_percent"].as_f64().unwrap() < 0.1);
    assert_eq!(v["saturated"], false);
}

#[test]
fn allocate_saturates_keeping_the_direction() {
    crate::common::init();
    let Sub::Allocate(a) = parse(&["allocate", "--force-pn", "0,300,0", "--json"]) else {
        unreachable!()
    };
    let v: serde_json::Value =
        serde_json::from_str(&magservo::allocate_cmd::run(&a).unwrap()).unwrap();
    assert_eq!(v["saturated"], true);
    let currents: Vec<f64> = serde_json::from_value(v["currents_a"].clone()).unwrap();
    assert!(currents.iter().all(|c| c.abs() <= 3.0 + 1e-12));
    let f: Vec<f64> = serde_json::from_value(v["force_pn"].clone()).unwrap();
    assert!(
        f[0].abs() < 1e-6 * f[1] && f[2].abs() < 1e-6 * f[1] && f[1] > 100.0,
        "{f:?}"
    );
}

#[test]
fn bad_allocation_input_is_a_clear_error() {
    crate::common::init();
    let Sub::Allocate(a) = parse(&[
        "allocate",
        "--model",
        "flux",
        "--method",
        "constant",
        "--force-pn",
        "1,0,0",
    ]) else {
        unreachable!()
    };
    let e = magservo::allocate_cmd::run(&a).unwrap_err().to_string();
    assert!(e.contains("constant"), "{e}");
    assert!(Wrap::try_parse_from(["magservo", "allocate", "--force-pn", "1,2"]).is_err());
}

#[test]
fn allocate_writes_its_direction_table() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("dls.csv");
    let Sub::Allocate(a) = parse(&["allocate", "--write-table", csv.to_str().unwrap()]) else {
        unreachable!()
    };
    magservo::allocate_cmd::run(&a).unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert!(lines
        .next()
        .unwrap()
        .starts_with("theta_deg,phi_deg,octant,input,c_xx"));
    // 19 x 36 nodes (10°) x 8 octants x 6 inputs.
    assert_eq!(lines.count(), 19 * 36 * 8 * 6);
}

#[test]
fn flux_response_csv_matches_theory_on_the_ideal_twin() {
    crate::common::init();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("fig6.csv");
    let Sub::FluxResponse(a) = parse(&[
        "flux-response",
        "--ideal",
        "--pole",
        "2",
        "--points",
        "3",
        "--out",
        csv.to_str().unwrap(),
    ]) else {
        unreachable!()
    };
    magservo::flux_cmd::run_flux_response(&a).unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "freq_hz,input_pole,output_pole,magnitude,phase_deg,theory_magnitude,theory_phase_deg"
    );
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    assert_eq!(rows.len(), 18);
    for r in &rows {
        let mag: f64 = r[3].parse().unwrap();
        let theory: f64 = r[5].parse().unwrap();
        assert!((mag - theory).abs() < 1e-9, "{r:?}");
        if r[1] == r[2] {
            let ph: f64 = r[4].parse().unwrap();
            let tph: f64 = r[6].parse().unwrap();
            assert!((ph - tph).abs() < 1e-6, "{r:?}");
        }
    }
}

#[test]
fn flux_control_removes_bias_and_hysteresis() {
    crate::common::init();
    let Sub::FluxHysteresis(a) = parse(&["flux-hysteresis", "--cycles", "3"]) else {
        unreachable!()
    };
    let out = magservo::flux_cmd::run_flux_hysteresis(&a).unwrap();
    // Rows "P1 |v_d| | bias loop | bias loop".
    for line in out.lines().filter(|l| l.trim_start().starts_with('P')) {
        let nums: Vec<f64> = line
            .split(['|', ' '])
            .filter_map(|t| t.parse().ok())
            .collect();
        let [_, bias_open, loop_open, bias_closed, loop_closed] = nums[..] else {
            panic!("{line}")
        };
        assert!(bias_closed.abs() < 0.1 * bias_open.abs(), "{line}");
        assert!(loop_closed < 0.1 * loop_open, "{line}");
    }
}
