//! The compile report's keys agree with what the runtime's key generation makes: the same number
//! of keys and the same bytes (each key cut to the level of its last use, plus the bootstrapping
//! circuit's keys for a plan that bootstraps).
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_compiler::compile;
use fhec_compiler::cost::{key_memory, switching_key_bytes, BootstrapKeys};
use fhec_compiler::testutil::{dense, frames, options};
use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::plan::{CtOp, Plan};
use fhec_ir::{Graph, Op};
use fhec_runtime::bootstrap::params::TEST_INSECURE_BOOT_N11;
use fhec_runtime::bootstrap::BootstrapCircuit;
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::bootstraps::PlanBootstraps;
use fhec_runtime::exec::{
    bootstrap_declaration, circuit_key_levels, generate_keys, held_key_bytes, key_counts,
};

/// Dense and Tanh layers: rotations at several levels, ciphertext products (relinearisation).
fn mlp(layers: u64) -> Graph {
    let mut g = Graph::new();
    let mut v = g.add_input("x", vec![1, 8]);
    for layer in 0..layers {
        let h = dense(&mut g, &format!("fc{layer}"), v, 8, 8, 10 + 2 * layer).unwrap();
        v = g.add_node(&format!("tanh{layer}"), Op::Tanh, &[h]).unwrap();
    }
    let y = dense(&mut g, "head", v, 8, 4, 30).unwrap();
    g.add_output("y", y).unwrap();
    g
}

fn compile_mlp(layers: u64, bootstrap: bool) -> fhec_compiler::CompileOutput {
    let mut opts = options("TEST_INSECURE_N12_L8", 10).unwrap();
    if bootstrap {
        let (literal, spec) = bootstrap_declaration(TEST_INSECURE_BOOT_N11).unwrap();
        opts.params_name = TEST_INSECURE_BOOT_N11.into();
        opts.params = literal;
        opts.bootstrap = Some(spec);
    }
    opts.fingerprint = "report-keys".into();
    let cal = frames(&[1, 8], 32, 11, 1.0).unwrap();
    compile(mlp(layers), opts, cal, None, false).unwrap()
}

/// The circuit's keys with their levels, as the compiler's count takes them (what `fhec compile`
/// passes to `count_bootstrap_keys`).
fn circuit_keys(circuit: &BootstrapCircuit) -> BootstrapKeys {
    let levels = circuit_key_levels(circuit);
    BootstrapKeys {
        rotations: levels
            .rotations
            .iter()
            .map(|&(k, l)| (k, l as u32))
            .collect(),
        conjugation_level: levels.conjugation as u32,
        relinearization_level: levels.relinearization as u32,
    }
}

/// Every circuit the plan bootstraps with (the full-slot one and the sparse-slot ones), merged as
/// keygen merges them.
fn bootstrap_keys(plan: &Plan, params: &Parameters) -> BootstrapKeys {
    let set = PlanBootstraps::new(plan, params).unwrap().unwrap();
    let mut keys = BootstrapKeys::default();
    for n in set.slot_counts() {
        keys.merge(&circuit_keys(set.circuit(Some(n)).unwrap()));
    }
    keys
}

/// How many of the plan's bootstraps are sparse-slot ones.
fn sparse_bootstraps(plan: &Plan) -> usize {
    plan.instrs
        .iter()
        .filter(|i| i.op.bootstrap_slots().is_some_and(|n| n < plan.slots))
        .count()
}

#[test]
fn a_plan_without_bootstrapping_counts_the_keys_keygen_makes() {
    let out = compile_mlp(1, false);
    let plan = &out.plan;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let counts = key_counts(plan, &params).unwrap();
    let report = &out.report;
    assert_eq!(report.keys as u64, counts.total(), "{counts:?}");
    assert_eq!(report.rotation_keys, counts.rotations);
    assert_eq!(report.key_bytes, counts.bytes);
    assert_eq!(report.bootstrap_rotation_keys, Some(0));
    // Not just the same formula: the keys generated hold exactly these bytes.
    let keys = generate_keys(plan, &params, None).unwrap();
    assert_eq!(held_key_bytes(&keys.eval), report.key_bytes);
    // And the truncation is real: the plan's rotations run below the top level, so the keys are
    // smaller than as many full-level keys.
    let switching = counts.rotations + usize::from(counts.relinearization);
    assert!(
        report.key_bytes < switching as u64 * switching_key_bytes(&plan.params),
        "{} bytes for {switching} keys",
        report.key_bytes
    );
}

#[test]
fn a_bootstrapping_plan_counts_the_circuit_keys_once_they_are_given() {
    let mut out = compile_mlp(3, true);
    let plan = out.plan.clone();
    assert!(
        plan.instrs
            .iter()
            .any(|i| matches!(i.op, CtOp::Bootstrap { .. })),
        "the plan does not bootstrap"
    );
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let counts = key_counts(&plan, &params).unwrap();
    // Without the circuit's rotations the report says so and counts less.
    assert_eq!(out.report.bootstrap_rotation_keys, None);
    assert!(out.report.key_bytes < counts.bytes);
    assert!(out
        .report
        .to_text()
        .contains("without the bootstrapping circuit's rotation keys"));
    // The dense layers' values repeat every few slots: their refreshes take the sparse circuit, whose
    // keys the count must include (keygen makes the union of every circuit's keys; the bundled model
    // below has two circuits).
    assert!(
        sparse_bootstraps(&plan) > 0,
        "the plan has no sparse-slot bootstrap"
    );
    let peak_before = out.report.predicted_peak_bytes;
    let circuit = bootstrap_keys(&plan, &params);
    out.report.count_bootstrap_keys(&plan, &circuit);
    let report = &out.report;
    assert_eq!(report.keys as u64, counts.total(), "{counts:?}");
    assert_eq!(report.rotation_keys, counts.rotations);
    assert_eq!(
        report.bootstrap_rotation_keys,
        Some(counts.bootstrap_rotations)
    );
    assert_eq!(report.key_bytes, counts.bytes);
    assert_eq!(
        report.predicted_peak_bytes - peak_before,
        counts.bytes - key_memory(&plan, None).bytes,
        "the peak memory grows by the keys added"
    );
    let memory = key_memory(&plan, Some(&circuit));
    assert!(memory.conjugation && memory.relinearization);
    assert_eq!(memory.encapsulation, counts.encapsulation);
    // The circuit's keys are cut to their levels: fewer bytes than the same keys at full level,
    // with the same number of keys.
    let rotations: Vec<i64> = circuit.rotations.iter().map(|&(k, _)| k).collect();
    let full = key_memory(
        &plan,
        Some(&BootstrapKeys::at_level(&rotations, plan.max_level())),
    );
    assert_eq!(full.total(), memory.total());
    assert!(
        memory.bytes < full.bytes,
        "{} bytes at the circuit's levels, {} at full level",
        memory.bytes,
        full.bytes
    );
    // And the keys keygen makes hold exactly the counted bytes.
    let keys = generate_keys(&plan, &params, None).unwrap();
    let bootstrap = keys.bootstrap.as_ref().unwrap();
    assert_eq!(
        held_key_bytes(&keys.eval) + bootstrap.switch_back_bytes(),
        report.key_bytes
    );
    assert!(report.to_text().contains(&format!(
        "{} of them for bootstrapping",
        counts.bootstrap_rotations
    )));
}

#[test]
fn the_bundled_small_model_at_2_16_counts_what_keygen_would_make() {
    // The bundled model as `fhec compile --bootstrap-preset BOOT_N16_L10` compiles it: the key
    // figures are the runtime's, at a secure size (counted only: no key is generated).
    use fhec_runtime::bootstrap::params::BOOT_N16;
    let dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/small");
    let graph = fhec_onnx::import_file(&dir.join("navigation.onnx")).unwrap();
    let batch = fhec_ir::npy::read_npy(&dir.join("calibration.npy")).unwrap();
    let cal: Vec<Vec<fhec_ir::Tensor>> = fhec_ir::split_frames(&graph, &batch)
        .unwrap()
        .into_iter()
        .map(|t| vec![t])
        .collect();
    let (literal, spec) = bootstrap_declaration(BOOT_N16).unwrap();
    let mut opts = options("N16_L30", 10).unwrap();
    opts.params_name = BOOT_N16.into();
    opts.params = literal;
    opts.bootstrap = Some(spec);
    opts.relu = fhec_compiler::ReluMethod::default();
    let mut out = compile(graph, opts, cal, None, false).unwrap();
    let plan = out.plan.clone();
    let params = Parameters::new(&plan.params, AllowInsecure::No).unwrap();
    let counts = key_counts(&plan, &params).unwrap();
    let full_level = out.report.keys as u64 * switching_key_bytes(&plan.params);
    // The dense blocks' refreshes are sparse-slot ones (2^9 slots): two circuits' keys.
    let sparse = sparse_bootstraps(&plan);
    assert!(sparse > 0, "no sparse-slot bootstrap in the bundled plan");
    let set = PlanBootstraps::new(&plan, &params).unwrap().unwrap();
    assert!(set.slot_counts().len() >= 2, "{:?}", set.slot_counts());
    let full_circuit = key_memory(
        &plan,
        Some(&BootstrapKeys::at_level(&set.rotations(), plan.max_level())),
    );
    out.report
        .count_bootstrap_keys(&plan, &bootstrap_keys(&plan, &params));
    let gib = |b: u64| b as f64 / f64::from(1u32 << 30);
    println!(
        "small model ({sparse} sparse-slot bootstraps, circuits {:?}): report {} keys, {:.2} GiB (the circuit's keys at full level {:.2} GiB, every \
         key at full level {:.2} GiB); runtime {} keys, {:.2} GiB; predicted peak {:.2} GiB",
        set.slot_counts(),
        out.report.keys,
        gib(out.report.key_bytes),
        gib(full_circuit.bytes),
        gib(full_level),
        counts.total(),
        gib(counts.bytes),
        gib(out.report.predicted_peak_bytes)
    );
    assert_eq!(out.report.keys as u64, counts.total());
    assert_eq!(out.report.key_bytes, counts.bytes);
    assert!(out.report.key_bytes < full_circuit.bytes);
    assert_eq!(
        out.report.bootstrap_rotation_keys,
        Some(counts.bootstrap_rotations)
    );
}
