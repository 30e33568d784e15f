//! The plan format: verifier (levels, scales, rotations, liveness), simulator semantics, JSON and
//! binary round trips, on hand-built plans.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::{
    binary, simulate, verify, ConstData, ConstRun, Constant, CtId, CtOp, Instr, PackedCt, Plan,
    PlanError, PtId, SlotRun, TensorSignature, PLAN_FORMAT_VERSION,
};

fn ins(out: u32, op: CtOp, level: u32, log_scale: f64) -> Instr {
    Instr {
        out: CtId(out),
        op,
        level,
        log_scale,
        node: None,
        free_after: Vec::new(),
    }
}

fn sig(name: &str, value: u32, level: u32, log_scale: f64, count: usize) -> TensorSignature {
    TensorSignature {
        name: name.into(),
        shape: vec![count],
        cts: vec![PackedCt {
            value: CtId(value),
            level,
            log_scale,
            period: 8,
            runs: vec![SlotRun {
                slot_start: 0,
                slot_step: 1,
                element_start: 0,
                element_step: 1,
                count,
            }],
        }],
    }
}

/// y = rescale((x + rot(x, 1)) * c): level 2 -> 1, scale 2^40.
fn small_plan() -> Plan {
    let params = CkksParamsLiteral::preset("TEST_INSECURE_N10_L4").unwrap();
    let slots = 1usize << params.log_slots;
    Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "hand".into(),
        model_fingerprint: "f".into(),
        source_model: None,
        params,
        bootstrap: None,
        slots,
        inputs: vec![sig("x", 0, 2, 40.0, 8)],
        outputs: vec![sig("y", 4, 1, 40.0, 8)],
        constants: vec![Constant {
            label: "c".into(),
            data: ConstData::Real(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]),
        }],
        instrs: vec![
            ins(0, CtOp::Input { input: 0, ct: 0 }, 2, 40.0),
            ins(
                1,
                CtOp::Rotate {
                    x: CtId(0),
                    steps: 1,
                    hoist: None,
                },
                2,
                40.0,
            ),
            ins(
                2,
                CtOp::Add {
                    a: CtId(0),
                    b: CtId(1),
                },
                2,
                40.0,
            ),
            ins(
                3,
                CtOp::MulPlain {
                    x: CtId(2),
                    c: PtId(0),
                    pt_log_scale: 40.0,
                },
                2,
                80.0,
            ),
            ins(4, CtOp::Rescale { x: CtId(3) }, 1, 40.0),
        ],
        rotations: vec![1],
        needs_conjugation: false,
        blocks: Vec::new(),
        domains: Vec::new(),
        nodes: Vec::new(),
    }
}

#[test]
fn valid_plan_verifies_and_simulates_exactly() {
    let plan = small_plan();
    let summary = verify(&plan).unwrap();
    assert_eq!(summary.depth_used, 1);
    let x: Vec<f64> = (0..8).map(|i| i as f64).collect();
    let out = simulate(&plan, std::slice::from_ref(&x)).unwrap();
    // Input period 8 replicates x, so rot(x, 1)[7] = x[0]; exact arithmetic on small integers.
    let want: Vec<f64> = (0..8)
        .map(|i| (x[i] + x[(i + 1) % 8]) * (i as f64 + 1.0))
        .collect();
    assert_eq!(out.outputs[0], want);
}

#[test]
fn json_and_binary_round_trip() {
    let plan = small_plan();
    assert_eq!(Plan::from_json(&plan.to_json().unwrap()).unwrap(), plan);
    let bytes = binary::to_bytes(&plan).unwrap();
    assert_eq!(binary::from_bytes(&bytes).unwrap(), plan);
    assert_eq!(binary::read_any(&bytes).unwrap(), plan);
    // Truncated and tampered files are refused with a message, not a panic.
    assert!(matches!(
        binary::from_bytes(&bytes[..bytes.len() - 3]),
        Err(PlanError::Binary { .. })
    ));
    let mut wrong_version = bytes.clone();
    wrong_version[8] = 99;
    assert!(matches!(
        binary::from_bytes(&wrong_version),
        Err(PlanError::Version { found: 99, .. })
    ));
}

#[test]
fn verifier_catches_each_kind_of_error() {
    let mut p = small_plan();
    p.rotations = vec![];
    assert!(matches!(
        verify(&p),
        Err(PlanError::MissingRotation { index: 1, .. })
    ));

    let mut p = small_plan();
    p.rotations = vec![1, 2];
    assert!(matches!(
        verify(&p),
        Err(PlanError::UnusedRotation { steps: 2 })
    ));

    let mut p = small_plan();
    p.instrs[4].level = 2;
    assert!(matches!(
        verify(&p),
        Err(PlanError::LevelMismatch { index: 4, .. })
    ));

    let mut p = small_plan();
    p.instrs[3].log_scale = 79.0;
    assert!(matches!(
        verify(&p),
        Err(PlanError::ScaleMismatch { index: 3, .. })
    ));

    let mut p = small_plan();
    p.instrs[1].free_after = vec![CtId(0)];
    assert!(matches!(
        verify(&p),
        Err(PlanError::UseAfterFree { index: 2, .. })
    ));

    let mut p = small_plan();
    p.instrs[2].op = CtOp::Add {
        a: CtId(0),
        b: CtId(3),
    };
    assert!(matches!(
        verify(&p),
        Err(PlanError::Undefined { index: 2, .. })
    ));

    // Rescaling at level 0 exhausts the chain.
    let mut p = small_plan();
    p.inputs[0].cts[0].level = 0;
    for i in &mut p.instrs[..4] {
        i.level = 0;
    }
    assert!(matches!(
        verify(&p),
        Err(PlanError::ScaleOverflow { index: 3, .. }) | Err(PlanError::DepthExhausted { .. })
    ));

    // A product must be relinearised before it is rotated.
    let mut p = small_plan();
    p.instrs[2] = ins(
        2,
        CtOp::MulCt {
            a: CtId(0),
            b: CtId(1),
        },
        2,
        80.0,
    );
    p.instrs[3] = ins(
        3,
        CtOp::Rotate {
            x: CtId(2),
            steps: 1,
            hoist: None,
        },
        2,
        80.0,
    );
    assert!(matches!(
        verify(&p),
        Err(PlanError::NotRelinearized { index: 3, .. })
    ));

    // Bootstrapping needs parameters that declare it.
    let mut p = small_plan();
    p.instrs[4] = ins(4, CtOp::bootstrap(CtId(2)), 4, 40.0);
    assert!(matches!(
        verify(&p),
        Err(PlanError::NoBootstrapping { index: 4 })
    ));
}

#[test]
fn simulator_rotation_is_cyclic_over_all_slots() {
    let mut p = small_plan();
    // An unreplicated input (period = slots): rot by 1 brings slot 0's value to the last slot.
    let slots = p.slots;
    p.inputs[0].cts[0].period = slots;
    p.outputs = vec![TensorSignature {
        name: "r".into(),
        shape: vec![slots],
        cts: vec![PackedCt {
            value: CtId(1),
            level: 2,
            log_scale: 40.0,
            period: slots,
            runs: vec![SlotRun {
                slot_start: 0,
                slot_step: 1,
                element_start: 0,
                element_step: 1,
                count: slots,
            }],
        }],
    }];
    p.instrs.truncate(2);
    let x: Vec<f64> = (0..8).map(|i| i as f64 + 1.0).collect();
    let out = simulate(&p, &[x]).unwrap();
    assert_eq!(out.outputs[0][0], 2.0);
    assert_eq!(out.outputs[0][7], 0.0);
    assert_eq!(out.outputs[0][slots - 1], 1.0);
}

/// A runs constant: a uniform run, a run of distinct values that wraps past the period, an overlap.
fn runs_constant() -> ConstData {
    ConstData::Runs {
        len: 16,
        runs: vec![
            ConstRun::uniform(1, 3, 4, 0.5),
            ConstRun {
                start: 14,
                step: 1,
                count: 4,
                values: vec![1.0, 2.0, 3.0, 4.0],
            },
            ConstRun::uniform(0, 1, 1, -0.25),
        ],
    }
}

#[test]
fn runs_constant_at_and_expand_agree_with_hand_values() {
    let c = runs_constant();
    let mut want = [0.0; 16];
    for k in 0..4 {
        want[1 + 3 * k] += 0.5;
    }
    // 14, 15, then wrapping to 0, 1.
    for (k, s) in [14usize, 15, 0, 1].into_iter().enumerate() {
        want[s] += (k + 1) as f64;
    }
    want[0] += -0.25;
    let expanded = c.expand();
    for s in 0..32 {
        assert_eq!(c.at(s).re, want[s % 16], "slot {s}");
        assert_eq!(c.at(s).im, 0.0);
        assert_eq!(expanded[s % 16].re, want[s % 16]);
    }
    assert!(c.is_real());
    assert_eq!(c.len(), 16);
    assert_eq!(c.stored_values(), 6);
}

#[test]
fn runs_constant_round_trips_and_is_verified() {
    let mut plan = small_plan();
    plan.constants.push(Constant {
        label: "runs".into(),
        data: runs_constant(),
    });
    verify(&plan).unwrap();
    let bytes = binary::to_bytes(&plan).unwrap();
    assert_eq!(binary::from_bytes(&bytes).unwrap(), plan);
    assert_eq!(Plan::from_json(&plan.to_json().unwrap()).unwrap(), plan);
    assert!(matches!(
        binary::from_bytes(&bytes[..bytes.len() - 8]),
        Err(PlanError::Binary { .. })
    ));
    // A run longer than its period, and a run with the wrong number of values, are refused.
    for bad in [
        ConstRun::uniform(0, 6, 4, 1.0),
        ConstRun {
            start: 0,
            step: 1,
            count: 3,
            values: vec![1.0, 2.0],
        },
    ] {
        let mut p = plan.clone();
        p.constants[1].data = ConstData::Runs {
            len: 16,
            runs: vec![bad],
        };
        assert!(matches!(verify(&p), Err(PlanError::ConstantRun { .. })));
    }
}

/// A real plan is simulated on f64 slots, a plan with a complex constant on complex slots; on the same
/// real computation both give the same values to the bit (real inputs and constants keep every
/// imaginary part exactly zero).
#[test]
fn real_and_complex_simulation_agree() {
    let real = small_plan();
    let mut complex = real.clone();
    complex.constants.push(Constant {
        label: "unused".into(),
        data: ConstData::Complex {
            re: vec![0.0; 8],
            im: vec![1.0; 8],
        },
    });
    let x: Vec<f64> = (0..8).map(|i| 0.1 * i as f64 - 0.3).collect();
    let a = simulate(&real, std::slice::from_ref(&x)).unwrap();
    let b = simulate(&complex, std::slice::from_ref(&x)).unwrap();
    assert_eq!(a.outputs, b.outputs);
}
