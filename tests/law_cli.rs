//! `deep_ibvs law` against an independent numpy implementation of the
//! paper's formulas (tests/law_crosscheck.py), and its error handling.

use std::io::Write;
use std::process::{Command, Stdio};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

fn run_with_stdin(cmd: &mut Command, input: &str) -> String {
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {cmd:?}: {e} (run `make test`, which installs python3-numpy)"));
    child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{cmd:?} failed: {:?}", out.status);
    String::from_utf8(out.stdout).unwrap()
}

/// Random but plausible requests: a quadrilateral near the image centre,
/// every option exercised.
fn cases(n: usize) -> Vec<Value> {
    let mut rng = ChaCha8Rng::seed_from_u64(20261214);
    let mut out = Vec::new();
    for i in 0..n {
        let quad = |rng: &mut ChaCha8Rng| {
            let (cu, cv) = (rng.gen_range(220.0..420.0), rng.gen_range(160.0..320.0));
            let (hw, hh) = (rng.gen_range(40.0..120.0), rng.gen_range(30.0..80.0));
            let j = |rng: &mut ChaCha8Rng| rng.gen_range(-12.0..12.0);
            json!([
                [cu - hw + j(rng), cv - hh + j(rng)],
                [cu + hw + j(rng), cv - hh + j(rng)],
                [cu + hw + j(rng), cv + hh + j(rng)],
                [cu - hw + j(rng), cv + hh + j(rng)]
            ])
        };
        let mut req = json!({
            "corners": quad(&mut rng),
            "desired": quad(&mut rng),
            "fx": rng.gen_range(400.0..600.0),
            "fy": rng.gen_range(400.0..600.0),
            "cx": rng.gen_range(300.0..340.0),
            "cy": rng.gen_range(220.0..260.0),
        });
        match i % 4 {
            0 => req["depth"] = json!(rng.gen_range(0.5..3.0)),
            1 => req["depth"] = json!([0.7, 0.8, 0.9, 1.0].map(|d: f64| d * rng.gen_range(0.8..1.5))),
            2 => req["target_size"] = json!([0.3, 0.2]),
            _ => {
                req["depth"] = json!(1.2);
                req["desired_depth"] = json!(0.7);
            }
        }
        if i % 3 == 1 {
            req["gain"] = json!({"at_zero": 1.5, "at_infinity": 0.3, "slope_at_zero": 25.0});
        } else {
            req["gain"] = json!(rng.gen_range(0.05..1.0));
        }
        req["interaction"] = json!(["current", "desired", "mean"][i % 3]);
        if i % 5 == 2 {
            req["camera_to_body"] = json!({"xyz": [0.12, 0.01, -0.03], "rpy": [-1.5, 0.1, -1.6]});
        }
        out.push(req);
    }
    out
}

#[test]
fn agrees_with_an_independent_numpy_implementation() {
    let input: String = cases(60).iter().map(|c| format!("{c}\n")).collect();
    let ours = run_with_stdin(Command::new(env!("CARGO_BIN_EXE_deep_ibvs")).arg("law"), &input);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/law_crosscheck.py");
    let theirs = run_with_stdin(Command::new("/usr/bin/python3").arg(script), &input);
    let ours: Vec<Value> = ours.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let theirs: Vec<Value> = theirs.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(ours.len(), 60);
    assert_eq!(theirs.len(), 60);
    let mut worst: f64 = 0.0;
    for (i, (a, b)) in ours.iter().zip(theirs.iter()).enumerate() {
        assert!(a.get("error").is_none(), "case {i}: {a}");
        for key in ["camera_twist", "body_twist"] {
            let (x, y) = (a[key].as_array().unwrap(), b[key].as_array().unwrap());
            assert_eq!(x.len(), y.len());
            for (p, q) in x.iter().zip(y.iter()) {
                let d = (p.as_f64().unwrap() - q.as_f64().unwrap()).abs();
                worst = worst.max(d);
                assert!(d < 1e-9, "case {i} {key}: {p} vs {q}");
            }
        }
        let d = (a["error_norm"].as_f64().unwrap() - b["error_norm"].as_f64().unwrap()).abs();
        assert!(d < 1e-12, "case {i} error_norm");
        let (ca, cb) = (
            a["condition_number"].as_f64().unwrap(),
            b["condition_number"].as_f64().unwrap(),
        );
        assert!((ca - cb).abs() < 1e-9 * cb, "case {i} cond {ca} vs {cb}");
    }
    eprintln!("largest twist difference against numpy: {worst:.2e}");
}

#[test]
fn bad_lines_get_error_lines_and_the_command_goes_on() {
    let good = cases(1)[0].to_string();
    let mut nan_depth = cases(1)[0].clone();
    nan_depth["depth"] = json!("NaN");
    let mut negative = cases(1)[0].clone();
    negative["depth"] = json!(-0.5);
    let input = format!("{good}\nthis is not json\n{nan_depth}\n{negative}\n{{\"corners\": 3}}\n{good}\n");
    let out = run_with_stdin(Command::new(env!("CARGO_BIN_EXE_deep_ibvs")).arg("law"), &input);
    let lines: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 6, "{out}");
    assert!(lines[0].get("body_twist").is_some());
    for (i, l) in lines[1..5].iter().enumerate() {
        assert!(l["error"].is_string(), "line {}: {l}", i + 2);
        assert_eq!(l["line"], json!(i + 2));
    }
    assert!(lines[3]["error"].as_str().unwrap().contains("depth"));
    assert_eq!(lines[0], lines[5]);
}
