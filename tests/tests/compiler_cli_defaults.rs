//! `fhec compile` with no parameter options: the bundled (deep) models compile for the bootstrapping
//! preset BOOT_N16_L14, a shallow model for N16_L30 without bootstrapping (the pair `fhec infer`
//! uses), and an explicit `--params N16_L30` still refuses a circuit deeper than its levels.

use std::path::PathBuf;

use fhec_tests::{fhec, fixture_dir, ok};

fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fhec-cli-defaults-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn report(stdout: &str) -> serde_json::Value {
    serde_json::from_str(stdout).unwrap()
}

#[test]
fn the_default_compiles_the_bundled_model_for_the_bootstrapping_preset() {
    let dir = scratch("small");
    let model = repo_root().join("models/small/navigation.onnx");
    let plan = dir.join("small.fhecplan");
    let out = ok(&fhec(&[
        "compile",
        model.to_str().unwrap(),
        "-o",
        plan.to_str().unwrap(),
        "--json",
    ]));
    let r = report(&out);
    assert_eq!(r["params"], "BOOT_N16_L14", "{out}");
    assert_eq!(r["bootstrapping_declared"], true);
    let depth = r["depth_needed"].as_u64().unwrap();
    assert!(
        depth > 30,
        "the small model is deeper than N16_L30: {depth}"
    );
    let boots = r["bootstraps"].as_u64().unwrap();
    assert!(boots >= 1, "a circuit of depth {depth} bootstraps");
    // The placement search never ends worse than the greedy placement it starts from.
    let p = &r["placement"];
    assert!(
        p["seconds"].as_f64().unwrap() <= p["greedy_seconds"].as_f64().unwrap(),
        "{p}"
    );
    assert_eq!(p["bootstraps"].as_u64().unwrap(), boots);
    assert!(r["params_choice"]
        .as_str()
        .unwrap()
        .contains("more than N16_L30's 30"));
    assert!(plan.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_default_keeps_a_shallow_model_on_n16_l30_without_bootstrapping() {
    // SB3's PPO MLP export: depth 17 with the default error budget.
    let dir = scratch("mlp");
    let fixture = fixture_dir("sb3_ppo_mlp");
    let plan = dir.join("mlp.fhecplan");
    let out = ok(&fhec(&[
        "compile",
        fixture.join("model.onnx").to_str().unwrap(),
        "--calibration",
        fixture.join("input.npy").to_str().unwrap(),
        "-o",
        plan.to_str().unwrap(),
        "--json",
    ]));
    let r = report(&out);
    assert_eq!(r["params"], "N16_L30", "{out}");
    assert_eq!(r["bootstrapping_declared"], false);
    assert_eq!(r["bootstraps"], 0);
    assert!(r["depth_needed"].as_u64().unwrap() <= 30);
    assert!(r["placement"].is_null());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_explicit_params_refuses_a_deep_model_as_before() {
    let dir = scratch("explicit");
    let model = repo_root().join("models/small/navigation.onnx");
    let plan = dir.join("refused.fhecplan");
    let o = fhec(&[
        "compile",
        model.to_str().unwrap(),
        "--params",
        "N16_L30",
        "-o",
        plan.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr.contains("depth exhausted") && stderr.contains("declare"),
        "{stderr}"
    );
    assert!(!plan.exists(), "nothing is written on error");
    std::fs::remove_dir_all(&dir).unwrap();
}
