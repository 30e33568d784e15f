//! Paired bootstraps in the executor (`PlanExecutor::set_bootstrap_pairing`): two independent
//! full-slot refreshes of a plan run as one step, on hand-written plans at TEST_INSECURE_BOOT_N11
//! (N = 2^11, 1024 real slots, bootstrapping).
//!
//! Release mode only: bootstrapping keys and bootstraps take seconds there and minutes in debug.
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::plan::{
    CtId, CtOp, Instr, PackedCt, Plan, SlotRun, TensorSignature, PLAN_FORMAT_VERSION,
};
use fhec_runtime::bootstrap::params::TEST_INSECURE_BOOT_N11;
use fhec_runtime::bootstrap::BootstrapPreset;
use fhec_runtime::ckks::{Ciphertext, Parameters};
use fhec_runtime::exec::{
    encrypt_inputs, generate_keys, ExecOptions, ExecOutput, PlanDecryptor, PlanExecutor, Schedule,
};

const SLOTS: usize = 1024;

/// How the second bootstrap's input is made.
#[derive(Clone, Copy, PartialEq)]
enum Shape {
    /// From y alone: independent of the first bootstrap (a pair).
    Independent,
    /// From the first bootstrap's result: it depends on it (no pair).
    Dependent,
    /// Both inputs at level 0 with plan scales one bit apart, x's an input dropped to level 0 (no
    /// pair: no exact alignment there, and no product to lower x's label in).
    LevelZeroScales,
    /// The same with x's from a constant product 0.9 x (a pair: that product's factor is encoded a
    /// bit lower, so that x's input carries y's label).
    LevelZeroRelabel,
}

/// x, y (1024 values each) ->
///   a = bootstrap(x); n = -a; b = bootstrap(rescale(0.5 * y)); z = n + b
/// (`Dependent`: b = bootstrap(rescale(0.5 * n)), z = b + y; `LevelZeroScales`: both inputs dropped
/// to level 0, y's at a scale one bit lower). Outputs a, b and z. In plan order the first bootstrap
/// (instruction 2) comes before the second's input is computed (instructions 4, 5), and the negation
/// that reads it (3) before them: pairing must run 4 and 5 first, then 2 and 6 together, then 3.
fn pair_plan(shape: Shape) -> Plan {
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    let spec = preset.plan_spec();
    let literal = preset.literal.clone();
    let s = f64::from(literal.log_default_scale);
    let q = |l: u32| f64::from(literal.log_q[l as usize]);
    let top = spec.output_level;
    let mut instrs = Vec::new();
    let mut push = |out: u32, op: CtOp, level: u32, log_scale: f64, free: &[u32]| {
        instrs.push(Instr {
            out: CtId(out),
            op,
            level,
            log_scale,
            node: None,
            free_after: free.iter().map(|&v| CtId(v)).collect(),
        });
    };
    let v = CtId;
    push(0, CtOp::Input { input: 0, ct: 0 }, top, s, &[]);
    push(1, CtOp::Input { input: 1, ct: 0 }, top, s, &[]);
    match shape {
        Shape::Independent | Shape::Dependent => {
            push(2, CtOp::bootstrap(v(0)), top, s, &[0]);
            push(3, CtOp::Neg { x: v(2) }, top, s, &[]);
            let half_of = if shape == Shape::Independent { 1 } else { 3 };
            push(
                4,
                CtOp::MulConst {
                    x: v(half_of),
                    value: 0.5,
                    pt_log_scale: q(top),
                },
                top,
                s + q(top),
                if shape == Shape::Independent {
                    &[1]
                } else {
                    &[3]
                },
            );
            push(5, CtOp::Rescale { x: v(4) }, top - 1, s, &[4]);
            push(6, CtOp::bootstrap(v(5)), top, s, &[5]);
            if shape == Shape::Independent {
                push(7, CtOp::Add { a: v(3), b: v(6) }, top, s, &[3]);
            } else {
                push(7, CtOp::Add { a: v(6), b: v(1) }, top, s, &[1]);
            }
        }
        Shape::LevelZeroScales | Shape::LevelZeroRelabel => {
            if shape == Shape::LevelZeroScales {
                push(
                    2,
                    CtOp::DropLevel {
                        x: v(0),
                        levels: top,
                    },
                    0,
                    s,
                    &[0],
                );
            } else {
                // 0.9 x, rescaled (value 8), dropped to level 0.
                push(
                    8,
                    CtOp::MulConst {
                        x: v(0),
                        value: 0.9,
                        pt_log_scale: q(top),
                    },
                    top,
                    s + q(top),
                    &[0],
                );
                push(9, CtOp::Rescale { x: v(8) }, top - 1, s, &[8]);
                push(
                    2,
                    CtOp::DropLevel {
                        x: v(9),
                        levels: top - 1,
                    },
                    0,
                    s,
                    &[9],
                );
            }
            push(
                3,
                CtOp::MulConst {
                    x: v(1),
                    value: 0.5,
                    pt_log_scale: q(top) - 1.0,
                },
                top,
                s + q(top) - 1.0,
                &[1],
            );
            push(4, CtOp::Rescale { x: v(3) }, top - 1, s - 1.0, &[3]);
            push(
                5,
                CtOp::DropLevel {
                    x: v(4),
                    levels: top - 1,
                },
                0,
                s - 1.0,
                &[4],
            );
            push(6, CtOp::bootstrap(v(2)), top, s, &[2]);
            push(7, CtOp::bootstrap(v(5)), top, s, &[5]);
        }
    }
    let (a, b, z) = match shape {
        Shape::LevelZeroScales | Shape::LevelZeroRelabel => (6, 7, 7),
        _ => (2, 6, 7),
    };
    let packed = |value: u32, level: u32| PackedCt {
        value: CtId(value),
        level,
        log_scale: s,
        period: SLOTS,
        runs: vec![SlotRun {
            slot_start: 0,
            slot_step: 1,
            element_start: 0,
            element_step: 1,
            count: SLOTS,
        }],
    };
    let tensor = |name: &str, value: u32, level: u32| TensorSignature {
        name: name.into(),
        shape: vec![1, SLOTS],
        cts: vec![packed(value, level)],
    };
    Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "pairs".into(),
        model_fingerprint: "pairs".into(),
        source_model: None,
        slots: 1 << literal.log_slots,
        bootstrap: Some(spec),
        params: literal,
        inputs: vec![tensor("x", 0, top), tensor("y", 1, top)],
        outputs: vec![
            tensor("a", a, top),
            tensor("b", b, top),
            tensor("z", z, top),
        ],
        constants: Vec::new(),
        instrs,
        rotations: Vec::new(),
        needs_conjugation: false,
        blocks: Vec::new(),
        domains: Vec::new(),
        nodes: Vec::new(),
    }
}

/// Full-slot real messages of |m| <= 0.9 (the bootstrap's range is |m| <= 1).
fn messages() -> (Vec<f64>, Vec<f64>) {
    let x = (0..SLOTS).map(|i| 0.9 * (i as f64 * 0.37).sin()).collect();
    let y = (0..SLOTS)
        .map(|i| 0.8 * (i as f64 * 0.11 + 1.0).cos())
        .collect();
    (x, y)
}

fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

struct Setup {
    params: Parameters,
    dec: PlanDecryptor,
    cts: Vec<Vec<Ciphertext>>,
}

fn setup(plan: &Plan) -> (Setup, PlanExecutor<'_>) {
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let (x, y) = messages();
    let cts = encrypt_inputs(plan, &params, &keys.public, &[x, y]).unwrap();
    let dec = PlanDecryptor::new(&params, keys.secret).unwrap();
    let exec = PlanExecutor::with_bootstrap(plan, &params, keys.eval, keys.bootstrap).unwrap();
    (Setup { params, dec, cts }, exec)
}

fn run(exec: &PlanExecutor<'_>, s: &Setup, schedule: Schedule) -> ExecOutput {
    exec.run(
        s.cts.clone(),
        &ExecOptions {
            schedule,
            ..ExecOptions::default()
        },
    )
    .unwrap()
}

fn decrypted(plan: &Plan, s: &Setup, out: &ExecOutput) -> Vec<Vec<f64>> {
    plan.outputs
        .iter()
        .zip(&out.outputs)
        .map(|(sig, cts)| s.dec.decrypt_tensor(sig, cts).unwrap())
        .collect()
}

#[test]
fn independent_bootstraps_run_paired_and_match_the_unpaired_run_and_the_reference() {
    let plan = pair_plan(Shape::Independent);
    fhec_ir::plan::verify(&plan).unwrap();
    let (s, mut exec) = setup(&plan);
    assert_eq!(exec.bootstrap_pairs(), &[(2, 6)]);
    let (x, y) = messages();
    let want: Vec<Vec<f64>> = vec![
        x.clone(),
        y.iter().map(|v| 0.5 * v).collect(),
        x.iter().zip(&y).map(|(a, b)| 0.5 * b - a).collect(),
    ];
    // One bootstrap at N = 2^11 keeps the largest of 1024 slot errors below 2^-20 (exec/bootstraps.rs
    // test; docs/bootstrapping.md: ~26 bits mean); z adds two refreshed values: 2^-19.
    let bound = 2f64.powi(-19);
    let mut paired_outputs = Vec::new();
    for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
        let out = run(&exec, &s, schedule);
        assert_eq!(out.stats.paired_bootstraps, 1, "{schedule:?}");
        assert_eq!(out.stats.bootstraps, 2, "{schedule:?}");
        assert_eq!(out.stats.instructions, plan.instrs.len());
        assert!(out.stats.op_seconds.bootstraps > 0.0);
        for (k, got) in decrypted(&plan, &s, &out).iter().enumerate() {
            let e = max_abs(got, &want[k]);
            assert!(
                e < bound,
                "{schedule:?}: output {k} off the reference by {e:e}"
            );
        }
        // The run is deterministic whatever the schedule: the same ciphertexts.
        if let Some(first) = paired_outputs.first() {
            assert!(first == &out.outputs, "{schedule:?} gave other ciphertexts");
        }
        paired_outputs.push(out.outputs);
        // The outputs keep the plan's levels and the bootstrap's default scale.
        for cts in paired_outputs.last().unwrap() {
            assert_eq!(
                cts[0].level(),
                plan.bootstrap.as_ref().unwrap().output_level as usize
            );
            assert_eq!(cts[0].scale(), s.params.default_scale());
        }
    }
    exec.set_bootstrap_pairing(false);
    let off = run(&exec, &s, Schedule::Sequential);
    assert_eq!(off.stats.paired_bootstraps, 0);
    assert_eq!(off.stats.bootstraps, 2);
    let unpaired = decrypted(&plan, &s, &off);
    let paired = decrypted(
        &plan,
        &s,
        &ExecOutput {
            outputs: paired_outputs.remove(0),
            blocks: Vec::new(),
            stats: off.stats.clone(),
        },
    );
    for k in 0..3 {
        let e = max_abs(&paired[k], &unpaired[k]);
        assert!(e < bound, "output {k}: paired vs unpaired {e:e}");
        assert!(max_abs(&unpaired[k], &want[k]) < bound);
    }
}

#[test]
fn switched_off_the_run_is_the_unpaired_schedule_exactly() {
    let plan = pair_plan(Shape::Independent);
    let (s, mut exec) = setup(&plan);
    exec.set_bootstrap_pairing(false);
    let seq = run(&exec, &s, Schedule::Sequential);
    let par = run(&exec, &s, Schedule::Parallel { width: 2 });
    for out in [&seq, &par] {
        assert_eq!(out.stats.paired_bootstraps, 0);
        assert_eq!(out.stats.bootstraps, 2);
    }
    // Two single bootstraps, in plan order or not: the same ciphertexts bit for bit, and the
    // in-order live-byte peak is the plan's own in-order count (nothing is held for a pair).
    assert!(seq.outputs == par.outputs);
    assert_eq!(
        seq.stats.peak_live_bytes,
        seq.stats.sequential_peak_live_bytes
    );
}

#[test]
fn dependent_bootstraps_and_level_zero_inputs_of_different_scales_do_not_pair() {
    for shape in [Shape::Dependent, Shape::LevelZeroScales] {
        let plan = pair_plan(shape);
        fhec_ir::plan::verify(&plan).unwrap();
        let (s, exec) = setup(&plan);
        assert!(exec.bootstrap_pairs().is_empty());
        let out = run(&exec, &s, Schedule::Parallel { width: 2 });
        assert_eq!(out.stats.paired_bootstraps, 0);
        assert_eq!(out.stats.bootstraps, 2);
        let (x, y) = messages();
        let got = decrypted(&plan, &s, &out);
        let bound = 2f64.powi(-19);
        if shape == Shape::Dependent {
            // b = bootstrap(-x / 2), z = b + y.
            let b: Vec<f64> = x.iter().map(|v| -0.5 * v).collect();
            assert!(max_abs(&got[1], &b) < bound);
            let z: Vec<f64> = b.iter().zip(&y).map(|(p, q)| p + q).collect();
            assert!(max_abs(&got[2], &z) < bound);
        } else {
            assert!(max_abs(&got[0], &x) < bound);
            let b: Vec<f64> = y.iter().map(|v| 0.5 * v).collect();
            assert!(max_abs(&got[1], &b) < bound);
        }
    }
}

#[test]
fn level_zero_inputs_of_different_labels_pair_when_one_label_can_be_lowered() {
    let plan = pair_plan(Shape::LevelZeroRelabel);
    fhec_ir::plan::verify(&plan).unwrap();
    let (s, mut exec) = setup(&plan);
    // x's input (0.9 x at 2^s) is relabelled onto y's (2^(s-1)): the bootstraps (instructions 8, 9) pair.
    assert_eq!(exec.bootstrap_pairs(), &[(8, 9)]);
    let (x, y) = messages();
    let a: Vec<f64> = x.iter().map(|v| 0.9 * v).collect();
    let b: Vec<f64> = y.iter().map(|v| 0.5 * v).collect();
    // As above: one bootstrap's worst slot at N = 2^11 stays under 2^-20; the lowered label
    // doubles a's bootstrap noise relative to its message: 2^-19.
    let bound = 2f64.powi(-19);
    let mut runs = Vec::new();
    for on in [true, false] {
        exec.set_bootstrap_pairing(on);
        let out = run(&exec, &s, Schedule::Parallel { width: 2 });
        assert_eq!(out.stats.paired_bootstraps, usize::from(on));
        assert_eq!(out.stats.bootstraps, 2);
        let got = decrypted(&plan, &s, &out);
        let (ea, eb) = (max_abs(&got[0], &a), max_abs(&got[1], &b));
        assert!(
            ea < bound && eb < bound,
            "pairing {on}: errors {ea:e}, {eb:e}"
        );
        for cts in &out.outputs {
            assert_eq!(cts[0].scale(), s.params.default_scale());
        }
        runs.push(got);
    }
    for k in 0..2 {
        let e = max_abs(&runs[0][k], &runs[1][k]);
        assert!(e < bound, "output {k}: paired vs unpaired {e:e}");
    }
}
