//! The plan executor against the cleartext slot simulator (the plan format's reference semantics) on
//! small hand-written plans that use every op but bootstrapping; the level/scale divergence check; the
//! key and ciphertext files bound to a plan.

#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_ir::ckks_params::{AllowInsecure, CkksParamsLiteral};
use fhec_ir::plan::{
    simulate, verify, BlockMarker, ConstData, Constant, CtId, CtOp, Instr, PackedCt, Plan, PtId,
    SlotRun, TensorSignature, PLAN_FORMAT_VERSION,
};
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::files::{
    ciphertexts_from_bytes, ciphertexts_to_bytes, eval_keys_from_bytes, eval_keys_to_bytes,
    public_key_from_bytes, public_key_to_bytes, FileKind,
};
use fhec_runtime::exec::synthetic::{independent_chains, CHAIN_WIDTH};
use fhec_runtime::exec::ExecStats;
use fhec_runtime::exec::{
    encrypt_inputs, generate_keys, held_key_bytes, key_counts, ExecError, ExecOptions,
    PlanDecryptor, PlanExecutor, ProgressBar, Schedule,
};

const PRESET: &str = "TEST_INSECURE_N10_L4";

fn run_of(count: usize) -> Vec<SlotRun> {
    vec![SlotRun {
        slot_start: 0,
        slot_step: 1,
        element_start: 0,
        element_step: 1,
        count,
    }]
}

/// A plan over 8 input values (period 8, replicated over 512 slots) that exercises rotations (two in a
/// hoist group), plaintext and constant products, a ciphertext square with relinearisation, rescales,
/// conjugation, addition, subtraction, negation and a level drop. `fingerprint` names the plan.
fn small_plan(fingerprint: &str) -> Plan {
    let params = CkksParamsLiteral::preset(PRESET).unwrap();
    let slots = 1usize << params.log_slots;
    let top = params.max_level() as u32;
    let s = f64::from(params.log_default_scale);
    let q = |l: u32| f64::from(params.log_q[l as usize]);
    let mut instrs = Vec::new();
    let mut push = |out: u32, op: CtOp, level: u32, log_scale: f64, free: &[u32]| {
        instrs.push(Instr {
            out: CtId(out),
            op,
            level,
            log_scale,
            node: Some(0),
            free_after: free.iter().map(|&v| CtId(v)).collect(),
        });
    };
    let v = CtId;
    push(0, CtOp::Input { input: 0, ct: 0 }, top, s, &[]);
    push(
        1,
        CtOp::Rotate {
            x: v(0),
            steps: 1,
            hoist: Some(0),
        },
        top,
        s,
        &[],
    );
    push(
        2,
        CtOp::Rotate {
            x: v(0),
            steps: 3,
            hoist: Some(0),
        },
        top,
        s,
        &[],
    );
    push(3, CtOp::Add { a: v(1), b: v(2) }, top, s, &[1, 2]);
    push(
        4,
        CtOp::MulPlain {
            x: v(3),
            c: PtId(0),
            pt_log_scale: s,
        },
        top,
        2.0 * s,
        &[3],
    );
    push(
        5,
        CtOp::Rescale { x: v(4) },
        top - 1,
        2.0 * s - q(top),
        &[4],
    );
    let s5 = 2.0 * s - q(top);
    push(6, CtOp::MulCt { a: v(5), b: v(5) }, top - 1, 2.0 * s5, &[]);
    push(7, CtOp::Relinearize { x: v(6) }, top - 1, 2.0 * s5, &[6]);
    push(
        8,
        CtOp::Rescale { x: v(7) },
        top - 2,
        2.0 * s5 - q(top - 1),
        &[7],
    );
    let s8 = 2.0 * s5 - q(top - 1);
    push(
        9,
        CtOp::AddConst {
            x: v(8),
            value: 0.5,
        },
        top - 2,
        s8,
        &[8],
    );
    push(
        10,
        CtOp::AddPlain {
            x: v(9),
            c: PtId(1),
        },
        top - 2,
        s8,
        &[9],
    );
    push(
        11,
        CtOp::MulConst {
            x: v(10),
            value: -0.75,
            pt_log_scale: s,
        },
        top - 2,
        s8 + s,
        &[10],
    );
    push(
        12,
        CtOp::Rescale { x: v(11) },
        top - 3,
        s8 + s - q(top - 2),
        &[11],
    );
    let s12 = s8 + s - q(top - 2);
    push(13, CtOp::Conjugate { x: v(12) }, top - 3, s12, &[]);
    push(14, CtOp::Sub { a: v(12), b: v(13) }, top - 3, s12, &[13]);
    push(15, CtOp::Neg { x: v(14) }, top - 3, s12, &[14]);
    push(
        16,
        CtOp::Add { a: v(15), b: v(12) },
        top - 3,
        s12,
        &[15, 12],
    );
    push(
        17,
        CtOp::DropLevel {
            x: v(16),
            levels: 1,
        },
        top - 4,
        s12,
        &[16],
    );
    let packed = |value: u32, level: u32, log_scale: f64| PackedCt {
        value: CtId(value),
        level,
        log_scale,
        period: 8,
        runs: run_of(8),
    };
    Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "hand".into(),
        model_fingerprint: fingerprint.into(),
        source_model: None,
        params,
        bootstrap: None,
        slots,
        inputs: vec![TensorSignature {
            name: "x".into(),
            shape: vec![1, 8],
            cts: vec![packed(0, top, s)],
        }],
        outputs: vec![TensorSignature {
            name: "y".into(),
            shape: vec![1, 8],
            cts: vec![packed(17, top - 4, s12)],
        }],
        constants: vec![
            Constant {
                label: "w".into(),
                data: ConstData::Real((0..8).map(|i| 0.3 - 0.1 * i as f64).collect()),
            },
            Constant {
                label: "b".into(),
                data: ConstData::Complex {
                    re: (0..8).map(|i| 0.05 * i as f64).collect(),
                    im: (0..8).map(|i| 0.02 * (i as f64 - 4.0)).collect(),
                },
            },
        ],
        instrs,
        rotations: vec![1, 3],
        needs_conjugation: true,
        blocks: vec![BlockMarker {
            name: "square".into(),
            ir_node: "n".into(),
            tensor: TensorSignature {
                name: "sq".into(),
                shape: vec![1, 8],
                cts: vec![packed(8, top - 2, s8)],
            },
        }],
        domains: Vec::new(),
        nodes: vec!["n".into()],
    }
}

fn params_of(plan: &Plan) -> Parameters {
    Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap()
}

fn input() -> Vec<f64> {
    (0..8).map(|i| (i as f64 * 0.7).sin()).collect()
}

#[test]
fn hand_plan_is_valid() {
    verify(&small_plan("a")).unwrap();
}

#[test]
fn executor_matches_the_simulator() {
    let plan = small_plan("a");
    let params = params_of(&plan);
    let keys = generate_keys(&plan, &params, None).unwrap();
    let cts = encrypt_inputs(&plan, &params, &keys.public, &[input()]).unwrap();
    let dec = PlanDecryptor::new(&params, keys.secret).unwrap();
    let exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    let out = exec
        .run(
            cts,
            &ExecOptions {
                keep_blocks: true,
                ..ExecOptions::default()
            },
        )
        .unwrap();
    let sim = simulate(&plan, &[input()]).unwrap();
    let got = dec
        .decrypt_tensor(&plan.outputs[0], &out.outputs[0])
        .unwrap();
    let block = dec
        .decrypt_tensor(&plan.blocks[0].tensor, &out.blocks[0])
        .unwrap();
    let err = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    };
    // Scale 2^40 at N = 2^10: fresh noise is ~2^-30 relative, key switching and three rescales add a few
    // bits; values are O(1). 2^-20 leaves ample room and still catches any wrong op or slot.
    let bound = 2f64.powi(-20);
    let e_out = err(&got, &sim.outputs[0]);
    let e_block = err(&block, &sim.blocks[0].1);
    assert!(
        e_out < bound,
        "output error {e_out:e}: {got:?} vs {:?}",
        sim.outputs[0]
    );
    assert!(e_block < bound, "block error {e_block:e}");
    assert!(got.iter().any(|v| v.abs() > 1e-3), "trivial output {got:?}");
    assert_eq!(out.stats.rotations, 2);
    assert_eq!(out.stats.hoisted_rotations, 2);
    assert_eq!(out.stats.instructions, plan.instrs.len());
}

/// Runs `plan` on `x` in order and with `Schedule::Parallel` of widths 2 and 4 from the same encrypted
/// inputs; returns the decrypted outputs of each run, after checking that every run produced exactly the
/// in-order ciphertexts and kept the live ciphertexts within the parallel bound.
fn run_both_ways(plan: &Plan, x: &[f64]) -> Vec<(ExecStats, Vec<f64>)> {
    let params = params_of(plan);
    let keys = generate_keys(plan, &params, None).unwrap();
    let cts = encrypt_inputs(plan, &params, &keys.public, &[x.to_vec()]).unwrap();
    let dec = PlanDecryptor::new(&params, keys.secret).unwrap();
    let exec = PlanExecutor::new(plan, &params, keys.eval).unwrap();
    let schedules = [
        Schedule::Sequential,
        Schedule::Parallel { width: 2 },
        Schedule::Parallel { width: 4 },
    ];
    let mut first: Option<Vec<Vec<fhec_runtime::ckks::Ciphertext>>> = None;
    let mut out = Vec::new();
    for schedule in schedules {
        let run = exec
            .run(
                cts.clone(),
                &ExecOptions {
                    keep_blocks: true,
                    schedule,
                    ..ExecOptions::default()
                },
            )
            .unwrap();
        // Every CKKS operation is deterministic given its operands, so any order gives the same
        // ciphertexts, bit for bit.
        match &first {
            None => first = Some(run.outputs.clone()),
            Some(f) => assert!(f == &run.outputs, "{schedule:?} gave other ciphertexts"),
        }
        let st = &run.stats;
        assert!(
            st.peak_live_ciphertexts <= 2 * st.sequential_peak_live_ciphertexts + 4,
            "{schedule:?}: {} live ciphertexts, in order {}",
            st.peak_live_ciphertexts,
            st.sequential_peak_live_ciphertexts
        );
        let got = dec
            .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
            .unwrap();
        out.push((run.stats, got));
    }
    out
}

#[test]
fn parallel_and_sequential_runs_agree_on_independent_ciphertexts() {
    let params = CkksParamsLiteral::preset(PRESET).unwrap();
    let chains = 4;
    let plan = independent_chains(params, chains, 2, "chains");
    verify(&plan).unwrap();
    let x: Vec<f64> = (0..chains * CHAIN_WIDTH)
        .map(|i| 0.9 * (i as f64 * 0.37).cos())
        .collect();
    let sim = simulate(&plan, std::slice::from_ref(&x)).unwrap();
    let runs = run_both_ways(&plan, &x);
    let (seq_stats, seq) = &runs[0];
    assert_eq!(seq_stats.widest_batch, 1);
    for (k, (stats, got)) in runs.iter().enumerate() {
        // The same decryption of the same ciphertexts (checked bit for bit above): equal to 2^-40,
        // i.e. exactly, and each within 2^-20 of the simulator (scale 2^40 at N = 2^10: fresh noise
        // ~2^-30, two squarings and key switches add a few bits; values are O(1)).
        let vs_seq = max_abs(got, seq);
        let vs_sim = max_abs(got, &sim.outputs[0]);
        assert!(
            vs_seq <= 2f64.powi(-40),
            "run {k}: {vs_seq:e} from the in-order run"
        );
        assert!(
            vs_sim < 2f64.powi(-20),
            "run {k}: {vs_sim:e} from the simulator"
        );
        if k > 0 {
            // The chains are independent: the parallel schedule runs several instructions at once.
            assert!(
                stats.widest_batch >= 2,
                "run {k}: widest batch {}",
                stats.widest_batch
            );
        }
        assert_eq!(stats.rotations, 3 * chains);
        assert_eq!(stats.hoisted_rotations, 3 * chains);
    }
    assert!(seq.iter().any(|v| v.abs() > 1e-2), "trivial output {seq:?}");
}

#[test]
fn parallel_schedule_runs_every_op_like_the_sequential_one() {
    // The hand plan (hoisted rotations, conjugation, level drop, block marker) in all schedules.
    let plan = small_plan("a");
    let runs = run_both_ways(&plan, &input());
    for (_, got) in &runs[1..] {
        assert!(max_abs(got, &runs[0].1) <= 2f64.powi(-40));
    }
}

fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn divergence_names_the_instruction() {
    let mut plan = small_plan("a");
    // Claim that the first rescale does not lower the level: the executor must refuse at instruction 5.
    plan.instrs[5].level += 1;
    let params = params_of(&plan);
    let keys = generate_keys(&plan, &params, None).unwrap();
    let cts = encrypt_inputs(&plan, &params, &keys.public, &[input()]).unwrap();
    let exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    let err = exec.run(cts, &ExecOptions::default()).unwrap_err();
    match &err {
        ExecError::Diverged { index, op, .. } => {
            assert_eq!(*index, 5);
            assert_eq!(*op, "rescale");
        }
        other => panic!("expected a divergence, got {other}"),
    }
    let text = err.to_string();
    assert!(
        text.contains("instruction 5") && text.contains("node n"),
        "{text}"
    );
}

#[test]
fn scale_divergence_is_caught() {
    let mut plan = small_plan("a");
    // A plaintext product annotated one bit off: far beyond the drift budget.
    plan.instrs[5].log_scale += 1.0;
    let params = params_of(&plan);
    let keys = generate_keys(&plan, &params, None).unwrap();
    let cts = encrypt_inputs(&plan, &params, &keys.public, &[input()]).unwrap();
    let exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    assert!(matches!(
        exec.run(cts, &ExecOptions::default()),
        Err(ExecError::Diverged { index: 5, .. })
    ));
}

#[test]
fn only_the_plan_keys_are_made_and_missing_ones_fail() {
    let plan = small_plan("a");
    let params = params_of(&plan);
    let counts = key_counts(&plan, &params).unwrap();
    let bar = ProgressBar::hidden();
    let keys = generate_keys(&plan, &params, Some(&bar)).unwrap();
    // Rotations 1 and 3 plus conjugation.
    assert_eq!(keys.eval.galois_elements().count(), 3);
    assert!(keys.eval.has_relin());
    // The count the report and the progress bar use: public, two rotations, conjugation,
    // relinearisation; the bar advanced once per key made.
    assert_eq!(
        (
            counts.rotations,
            counts.bootstrap_rotations,
            counts.conjugation,
            counts.relinearization,
            counts.encapsulation
        ),
        (2, 0, true, true, 0)
    );
    // The memory estimate (keys truncated to the level of their last use: relinearisation and
    // conjugation are used below the top) is what the generated keys hold, and less than full keys.
    assert_eq!(counts.bytes, held_key_bytes(&keys.eval));
    let (q, p) = (params.q().len(), params.p().len());
    let full_key = (q.div_ceil(params.alpha()) * 2 * (q + p) * params.n() * 8) as u64;
    assert!(
        counts.bytes < 4 * full_key,
        "{} >= {}",
        counts.bytes,
        4 * full_key
    );
    assert_eq!(counts.total(), 5);
    assert_eq!(bar.position(), counts.total());
    // A plan that rotates by a step its keys lack.
    let mut other = plan.clone();
    if let CtOp::Rotate { steps, .. } = &mut other.instrs[2].op {
        *steps = 5;
    }
    let cts = encrypt_inputs(&other, &params, &keys.public, &[input()]).unwrap();
    let exec = PlanExecutor::new(&other, &params, keys.eval).unwrap();
    let err = exec.run(cts, &ExecOptions::default()).unwrap_err();
    assert!(err.to_string().contains("rotation by 5"), "{err}");
}

#[test]
fn files_are_bound_to_their_plan() {
    let plan_a = small_plan("aaaa");
    let plan_b = small_plan("bbbb");
    let params = params_of(&plan_a);
    let keys = generate_keys(&plan_a, &params, None).unwrap();
    let eval = eval_keys_to_bytes(&plan_a, &keys.eval);
    let public = public_key_to_bytes(&plan_a, &keys.public);
    assert!(eval_keys_from_bytes(&plan_a, &params, &eval, "eval.keys").is_ok());
    // Same parameters, another plan: refused by the plan fingerprint.
    let err = eval_keys_from_bytes(&plan_b, &params, &eval, "eval.keys").unwrap_err();
    assert!(matches!(err, ExecError::PlanMismatch { .. }), "{err}");
    assert!(err.to_string().contains("another plan"), "{err}");
    assert!(public_key_from_bytes(&plan_b, &params, &public, "public.key").is_err());
    // A public key is not evaluation keys.
    assert!(matches!(
        eval_keys_from_bytes(&plan_a, &params, &public, "public.key"),
        Err(ExecError::BadFile { .. })
    ));

    let cts = encrypt_inputs(&plan_a, &params, &keys.public, &[input()]).unwrap();
    let bytes = ciphertexts_to_bytes(FileKind::InputCiphertexts, &plan_a, &cts);
    let back = ciphertexts_from_bytes(
        FileKind::InputCiphertexts,
        &plan_a,
        &params,
        &bytes,
        "in.ct",
    )
    .unwrap();
    assert_eq!(back, cts);
    // Truncated anywhere: an error, never a panic or a wrong ciphertext.
    for cut in [0, 7, 20, bytes.len() / 2, bytes.len() - 1] {
        let r = ciphertexts_from_bytes(
            FileKind::InputCiphertexts,
            &plan_a,
            &params,
            &bytes[..cut],
            "in.ct",
        );
        assert!(matches!(r, Err(ExecError::BadFile { .. })), "cut {cut}");
    }
    // One flipped bit in the middle of the payload.
    let mut tampered = bytes.clone();
    let mid = tampered.len() / 2;
    tampered[mid] ^= 0x10;
    let err = ciphertexts_from_bytes(
        FileKind::InputCiphertexts,
        &plan_a,
        &params,
        &tampered,
        "in.ct",
    )
    .unwrap_err();
    assert!(err.to_string().contains("corrupt"), "{err}");
    // Inputs are not outputs.
    assert!(ciphertexts_from_bytes(
        FileKind::OutputCiphertexts,
        &plan_a,
        &params,
        &bytes,
        "in.ct"
    )
    .is_err());
}

/// A plan shaped like the compiler's BSGS linear layers: a hoist group of rotations of one input
/// (steps 1, 2, 3) read by the plaintext products of two giant steps, each summed by a tree of additions
/// (one balanced, one left-deep), the second giant step rotated, the two added. A block marker on one
/// inner sum splits the first tree in two; a fourth sum adds products of a dropped input and of a
/// rescaled one (two different true scales); a fifth sums products of an unrelinearised square, which
/// the fused kernel does not take (it runs one instruction at a time). Outputs: the linear layer, and
/// the square's sum after relinearisation and rescale.
fn bsgs_plan() -> Plan {
    let params = CkksParamsLiteral::preset(PRESET).unwrap();
    let slots = 1usize << params.log_slots;
    let top = params.max_level() as u32;
    let s = f64::from(params.log_default_scale);
    let q = |l: u32| f64::from(params.log_q[l as usize]);
    let mut instrs = Vec::new();
    let mut next = 0u32;
    let mut push = |op: CtOp, level: u32, log_scale: f64, free: &[u32]| {
        instrs.push(Instr {
            out: CtId(next),
            op,
            level,
            log_scale,
            node: Some(0),
            free_after: free.iter().map(|&v| CtId(v)).collect(),
        });
        next += 1;
        next - 1
    };
    let v = CtId;
    let x = push(CtOp::Input { input: 0, ct: 0 }, top, s, &[]);
    let mut babies = vec![x];
    for k in 1..=3 {
        babies.push(push(
            CtOp::Rotate {
                x: v(x),
                steps: k,
                hoist: Some(0),
            },
            top,
            s,
            &[],
        ));
    }
    let mut constant = 0u32;
    let mut product = |push: &mut dyn FnMut(CtOp, u32, f64, &[u32]) -> u32,
                       of: u32,
                       level: u32,
                       in_scale: f64,
                       free: &[u32]| {
        constant += 1;
        push(
            CtOp::MulPlain {
                x: v(of),
                c: PtId(constant - 1),
                pt_log_scale: s,
            },
            level,
            in_scale + s,
            free,
        )
    };
    // Giant step 0: (p0 + p1) + (p2 + p3), the left half a block marker.
    let p: Vec<u32> = babies
        .iter()
        .map(|&b| product(&mut push, b, top, s, &[]))
        .collect();
    let a = push(
        CtOp::Add {
            a: v(p[0]),
            b: v(p[1]),
        },
        top,
        2.0 * s,
        &[p[0], p[1]],
    );
    let b = push(
        CtOp::Add {
            a: v(p[2]),
            b: v(p[3]),
        },
        top,
        2.0 * s,
        &[p[2], p[3]],
    );
    let g0 = push(CtOp::Add { a: v(a), b: v(b) }, top, 2.0 * s, &[a, b]);
    // Giant step 1: ((q0 + q1) + q2) + q3, each product freeing its rotation (the root must still
    // find them), then rotated by 4.
    let qs: Vec<u32> = babies
        .iter()
        .map(|&b| {
            let free = [b];
            product(&mut push, b, top, s, if b == x { &[] } else { &free })
        })
        .collect();
    let mut acc = push(
        CtOp::Add {
            a: v(qs[0]),
            b: v(qs[1]),
        },
        top,
        2.0 * s,
        &[qs[0], qs[1]],
    );
    for &t in &qs[2..] {
        acc = push(CtOp::Add { a: v(acc), b: v(t) }, top, 2.0 * s, &[acc, t]);
    }
    let g1 = push(
        CtOp::Rotate {
            x: v(acc),
            steps: 4,
            hoist: None,
        },
        top,
        2.0 * s,
        &[acc],
    );
    let lin = push(CtOp::Add { a: v(g0), b: v(g1) }, top, 2.0 * s, &[g0, g1]);
    let lin = push(
        CtOp::Rescale { x: v(lin) },
        top - 1,
        2.0 * s - q(top),
        &[lin],
    );
    let s1 = 2.0 * s - q(top);
    // Fourth sum at level top - 1: x dropped (scale 2^s) and x * 0.5 rescaled (drifted scale).
    let d = push(CtOp::DropLevel { x: v(x), levels: 1 }, top - 1, s, &[]);
    let h = push(
        CtOp::MulConst {
            x: v(x),
            value: 0.5,
            pt_log_scale: q(top),
        },
        top,
        s + q(top),
        &[],
    );
    let h = push(CtOp::Rescale { x: v(h) }, top - 1, s, &[h]);
    let e0 = product(&mut push, d, top - 1, s, &[d]);
    let e1 = product(&mut push, h, top - 1, s, &[h]);
    let e = push(
        CtOp::Add { a: v(e0), b: v(e1) },
        top - 1,
        2.0 * s,
        &[e0, e1],
    );
    let e = push(
        CtOp::Rescale { x: v(e) },
        top - 2,
        2.0 * s - q(top - 1),
        &[e],
    );
    // Fifth: products of the unrelinearised square x^2, summed, then relinearised and rescaled twice.
    let m = push(CtOp::MulCt { a: v(x), b: v(x) }, top, 2.0 * s, &[x]);
    let f0 = product(&mut push, m, top, 2.0 * s, &[]);
    let f1 = product(&mut push, m, top, 2.0 * s, &[m]);
    let f = push(CtOp::Add { a: v(f0), b: v(f1) }, top, 3.0 * s, &[f0, f1]);
    let f = push(CtOp::Relinearize { x: v(f) }, top, 3.0 * s, &[f]);
    let f = push(CtOp::Rescale { x: v(f) }, top - 1, 3.0 * s - q(top), &[f]);
    let sf = 3.0 * s - q(top) - q(top - 1);
    let f = push(CtOp::Rescale { x: v(f) }, top - 2, sf, &[f]);
    let se = 2.0 * s - q(top - 1);
    let packed = |value: u32, level: u32, log_scale: f64| PackedCt {
        value: CtId(value),
        level,
        log_scale,
        period: 8,
        runs: run_of(8),
    };
    let sig = |name: &str, value: u32, level: u32, log_scale: f64| TensorSignature {
        name: name.into(),
        shape: vec![1, 8],
        cts: vec![packed(value, level, log_scale)],
    };
    let constants = (0..constant)
        .map(|k| Constant {
            label: format!("w{k}"),
            data: ConstData::Real(
                (0..8)
                    .map(|i| 0.4 * ((k * 8 + i) as f64 * 0.61).sin())
                    .collect(),
            ),
        })
        .collect();
    Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "bsgs".into(),
        model_fingerprint: "bsgs".into(),
        source_model: None,
        params,
        bootstrap: None,
        slots,
        inputs: vec![sig("x", x, top, s)],
        outputs: vec![
            sig("y", lin, top - 1, s1),
            sig("e", e, top - 2, se),
            sig("f", f, top - 2, sf),
        ],
        constants,
        instrs,
        rotations: vec![1, 2, 3, 4],
        needs_conjugation: false,
        blocks: vec![BlockMarker {
            name: "half".into(),
            ir_node: "n".into(),
            tensor: sig("half", a, top, 2.0 * s),
        }],
        domains: Vec::new(),
        nodes: vec!["n".into()],
    }
}

#[test]
fn fused_sums_and_in_place_updates_give_the_unfused_ciphertexts() {
    let plan = bsgs_plan();
    verify(&plan).unwrap();
    let params = params_of(&plan);
    let keys = generate_keys(&plan, &params, None).unwrap();
    let x = input();
    let cts = encrypt_inputs(&plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let dec = PlanDecryptor::new(&params, keys.secret).unwrap();
    let mut exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    let sim = simulate(&plan, &[x]).unwrap();
    let mut reference: Option<Vec<Vec<fhec_runtime::ckks::Ciphertext>>> = None;
    for unfused in [true, false] {
        exec.set_fusion(!unfused);
        for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
            let run = exec
                .run(
                    cts.clone(),
                    &ExecOptions {
                        keep_blocks: true,
                        schedule,
                        ..ExecOptions::default()
                    },
                )
                .unwrap();
            // The same ciphertexts bit for bit (limbs and scales): a multiply-accumulate is exact
            // modulo each prime, and the fused scales replay the unfused run's f64 operations.
            match &reference {
                None => reference = Some(run.outputs.clone()),
                Some(r) => assert!(
                    r == &run.outputs,
                    "unfused {unfused}, {schedule:?}: other ciphertexts"
                ),
            }
            let st = &run.stats;
            if unfused {
                assert_eq!((st.fused_sums, st.fused_products), (0, 0));
                assert_eq!(st.in_place_ops, 0);
            } else {
                // The relinearisation of the square's sum and the final addition update their dying
                // operand in place (and give the same ciphertexts, checked above).
                assert!(st.in_place_ops >= 2, "{schedule:?}: {}", st.in_place_ops);
                // The block marker splits giant step 0 into {p0, p1} and {p2, p3}; then giant step 1
                // (4 products), the two-scale sum (2); the square's sum (2) runs one by one.
                assert_eq!(st.fused_sums, 4, "{schedule:?}");
                assert_eq!(st.fused_products, 10, "{schedule:?}");
                assert_eq!(st.fused_fallbacks, 1, "{schedule:?}");
            }
            assert_eq!(st.plaintexts_encoded, plan.constants.len());
            // Against the simulator: scale 2^40 at N = 2^10, fresh noise ~2^-30 relative, a key
            // switch and two rescales add a few bits, values O(1): 2^-20 catches any wrong slot,
            // constant or missing term (each term is ~0.1).
            for (k, sig) in plan.outputs.iter().enumerate() {
                let got = dec.decrypt_tensor(sig, &run.outputs[k]).unwrap();
                let err = max_abs(&got, &sim.outputs[k]);
                assert!(
                    err < 2f64.powi(-20),
                    "output {k} ({unfused}, {schedule:?}): {err:e}: {got:?} vs {:?}",
                    sim.outputs[k]
                );
                assert!(got.iter().any(|v| v.abs() > 1e-2), "trivial output {k}");
            }
            let half = dec
                .decrypt_tensor(&plan.blocks[0].tensor, &run.blocks[0])
                .unwrap();
            assert!(max_abs(&half, &sim.blocks[0].1) < 2f64.powi(-20));
        }
    }
}

#[test]
fn fused_sum_members_are_still_checked() {
    // An inner addition of giant step 1 annotated one bit off: the fused run must refuse at that
    // instruction, as the unfused one does, though the value is never formed.
    let mut plan = bsgs_plan();
    let inner = plan
        .instrs
        .iter()
        .enumerate()
        .filter(|(_, i)| matches!(i.op, CtOp::Add { .. }))
        .map(|(k, _)| k)
        .nth(3)
        .unwrap();
    plan.instrs[inner].log_scale += 1.0;
    let params = params_of(&plan);
    let keys = generate_keys(&plan, &params, None).unwrap();
    let cts = encrypt_inputs(&plan, &params, &keys.public, &[input()]).unwrap();
    let mut exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    for unfused in [false, true] {
        exec.set_fusion(!unfused);
        let err = exec.run(cts.clone(), &ExecOptions::default()).unwrap_err();
        match err {
            ExecError::Diverged { index, op, .. } => {
                assert_eq!((index, op), (inner, "add"), "unfused {unfused}");
            }
            other => panic!("expected a divergence, got {other}"),
        }
    }
}

/// CompG-shaped product chains at TEST_INSECURE_N10_L4: y = x^2 rescaled (MulCt -> Relinearize ->
/// Rescale); z1 = 0.25 x y + x y rescaled with the product the addition's right operand; z2 = y^2 +
/// 0.3 y y... written as Add(relin(y * y), 0.3 y at scale 2 y's) with the product left; and one chain
/// the executor must not fuse (its addition goes to a level drop, not a rescale). Returns the plan and
/// the indices of z1's addition and of the unfused chain's product.
fn products_plan() -> (Plan, usize, usize) {
    let params = CkksParamsLiteral::preset(PRESET).unwrap();
    let slots = 1usize << params.log_slots;
    let top = params.max_level() as u32;
    let s = f64::from(params.log_default_scale);
    let q = |l: u32| f64::from(params.log_q[l as usize]);
    let mut instrs: Vec<Instr> = Vec::new();
    let mut push = |op: CtOp, level: u32, log_scale: f64, free: &[u32]| {
        let next = instrs.len() as u32;
        instrs.push(Instr {
            out: CtId(next),
            op,
            level,
            log_scale,
            node: Some(0),
            free_after: free.iter().map(|&v| CtId(v)).collect(),
        });
        next
    };
    let v = CtId;
    let x = push(CtOp::Input { input: 0, ct: 0 }, top, s, &[]);
    let sq = push(CtOp::MulCt { a: v(x), b: v(x) }, top, 2.0 * s, &[]);
    let r = push(CtOp::Relinearize { x: v(sq) }, top, 2.0 * s, &[sq]);
    let sy = 2.0 * s - q(top);
    let y = push(CtOp::Rescale { x: v(r) }, top - 1, sy, &[r]);
    let d = push(CtOp::DropLevel { x: v(x), levels: 1 }, top - 1, s, &[x]);
    // z1: addend 0.25 d at scale 2^(s + sy), left; the product d * y right.
    let c = push(
        CtOp::MulConst {
            x: v(d),
            value: 0.25,
            pt_log_scale: sy,
        },
        top - 1,
        s + sy,
        &[],
    );
    let m = push(CtOp::MulCt { a: v(d), b: v(y) }, top - 1, s + sy, &[]);
    let mr = push(CtOp::Relinearize { x: v(m) }, top - 1, s + sy, &[m]);
    let add1 = push(CtOp::Add { a: v(c), b: v(mr) }, top - 1, s + sy, &[c, mr]);
    let z1 = push(
        CtOp::Rescale { x: v(add1) },
        top - 2,
        s + sy - q(top - 1),
        &[add1],
    );
    // z2: the product y * y left, the addend 0.3 y at scale 2^(2 sy) right.
    let m2 = push(CtOp::MulCt { a: v(y), b: v(y) }, top - 1, 2.0 * sy, &[]);
    let m2r = push(CtOp::Relinearize { x: v(m2) }, top - 1, 2.0 * sy, &[m2]);
    let c2 = push(
        CtOp::MulConst {
            x: v(y),
            value: 0.3,
            pt_log_scale: sy,
        },
        top - 1,
        2.0 * sy,
        &[],
    );
    let add2 = push(
        CtOp::Add {
            a: v(m2r),
            b: v(c2),
        },
        top - 1,
        2.0 * sy,
        &[m2r, c2],
    );
    let z2 = push(
        CtOp::Rescale { x: v(add2) },
        top - 2,
        2.0 * sy - q(top - 1),
        &[add2],
    );
    // Not fused: d^2 + 0.5 d * (d's scale), then a level drop instead of a rescale.
    let m3 = push(CtOp::MulCt { a: v(d), b: v(d) }, top - 1, 2.0 * s, &[]);
    let m3r = push(CtOp::Relinearize { x: v(m3) }, top - 1, 2.0 * s, &[m3]);
    let c3 = push(
        CtOp::MulConst {
            x: v(d),
            value: 0.5,
            pt_log_scale: s,
        },
        top - 1,
        2.0 * s,
        &[d],
    );
    let add3 = push(
        CtOp::Add {
            a: v(m3r),
            b: v(c3),
        },
        top - 1,
        2.0 * s,
        &[m3r, c3],
    );
    let w = push(
        CtOp::DropLevel {
            x: v(add3),
            levels: 1,
        },
        top - 2,
        2.0 * s,
        &[add3],
    );
    let packed = |value: u32, level: u32, log_scale: f64| PackedCt {
        value: CtId(value),
        level,
        log_scale,
        period: 8,
        runs: run_of(8),
    };
    let sig = |name: &str, value: u32, level: u32, log_scale: f64| TensorSignature {
        name: name.into(),
        shape: vec![1, 8],
        cts: vec![packed(value, level, log_scale)],
    };
    let (s1, s2) = (s + sy - q(top - 1), 2.0 * sy - q(top - 1));
    let plan = Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "products".into(),
        model_fingerprint: "products".into(),
        source_model: None,
        params,
        bootstrap: None,
        slots,
        inputs: vec![sig("x", x, top, s)],
        outputs: vec![
            sig("y", y, top - 1, sy),
            sig("z1", z1, top - 2, s1),
            sig("z2", z2, top - 2, s2),
            sig("w", w, top - 2, 2.0 * s),
        ],
        constants: Vec::new(),
        instrs,
        rotations: Vec::new(),
        needs_conjugation: false,
        blocks: Vec::new(),
        domains: Vec::new(),
        nodes: vec!["n".into()],
    };
    (plan, add1 as usize, m3 as usize)
}

#[test]
fn fused_products_match_the_unfused_run_and_the_simulator() {
    let (plan, _, _) = products_plan();
    verify(&plan).unwrap();
    let params = params_of(&plan);
    let keys = generate_keys(&plan, &params, None).unwrap();
    let x = input();
    let cts = encrypt_inputs(&plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let dec = PlanDecryptor::new(&params, keys.secret).unwrap();
    let mut exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    let sim = simulate(&plan, &[x]).unwrap();
    let run = |exec: &PlanExecutor, schedule| {
        exec.run(
            cts.clone(),
            &ExecOptions {
                schedule,
                ..ExecOptions::default()
            },
        )
        .unwrap()
    };
    exec.set_product_fusion(false);
    let plain = run(&exec, Schedule::Sequential);
    assert_eq!(plain.stats.fused_mul_rescales, 0);
    exec.set_product_fusion(true);
    let fused = run(&exec, Schedule::Sequential);
    // y, z1 and z2; w's chain ends in a level drop.
    assert_eq!(fused.stats.fused_mul_rescales, 3);
    assert_eq!(fused.stats.fused_fallbacks, 0);
    // In parallel: the same ciphertexts bit for bit (every operation is deterministic).
    let parallel = run(&exec, Schedule::Parallel { width: 2 });
    assert_eq!(parallel.stats.fused_mul_rescales, 3);
    assert!(
        parallel.outputs == fused.outputs,
        "parallel fused run differs"
    );
    // The in-order live-byte count holds the run to it exactly (members hold nothing).
    assert_eq!(
        fused.stats.peak_live_bytes,
        fused.stats.sequential_peak_live_bytes
    );
    exec.set_fusion(false);
    let unfused = run(&exec, Schedule::Sequential);
    assert_eq!(unfused.stats.fused_mul_rescales, 0);
    assert!(unfused.outputs == plain.outputs, "sums-only run differs");
    for (k, sig) in plan.outputs.iter().enumerate() {
        let (f, u) = (&fused.outputs[k][0], &unfused.outputs[k][0]);
        // Same level and the same scale to the bit: the fused scales replay the unfused f64 operations.
        assert_eq!(f.level(), u.level(), "output {k}");
        assert_eq!(f.scale().to_bits(), u.scale().to_bits(), "output {k}");
        let got = dec.decrypt_tensor(sig, &fused.outputs[k]).unwrap();
        let want = dec.decrypt_tensor(sig, &unfused.outputs[k]).unwrap();
        // Scale 2^40 at N = 2^10: fresh noise ~2^-30 relative, a key switch and a rescale add a few
        // bits; values O(0.1-1). 2^-20 catches a missing or wrong term (each is >= 0.01 here but for
        // slots near a zero of sin, which other slots make up for).
        let err = max_abs(&got, &sim.outputs[k]);
        assert!(
            err < 2f64.powi(-20),
            "output {k}: {err:e}: {got:?} vs {:?}",
            sim.outputs[k]
        );
        assert!(
            max_abs(&got, &want) < 2f64.powi(-20),
            "output {k} vs unfused"
        );
        assert!(got.iter().any(|v| v.abs() > 1e-2), "trivial output {k}");
    }
}

#[test]
fn fused_product_members_are_still_checked() {
    // z1's addition annotated one bit off: refused at that instruction, fused or not, though the
    // fused run never forms its value; likewise the unfused chain's product.
    for which in 0..2 {
        let (mut plan, add1, m3) = products_plan();
        let bad = [add1, m3][which];
        plan.instrs[bad].log_scale += 1.0;
        let params = params_of(&plan);
        let keys = generate_keys(&plan, &params, None).unwrap();
        let cts = encrypt_inputs(&plan, &params, &keys.public, &[input()]).unwrap();
        let mut exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
        for unfused in [false, true] {
            exec.set_fusion(!unfused);
            let err = exec.run(cts.clone(), &ExecOptions::default()).unwrap_err();
            match err {
                ExecError::Diverged { index, .. } => {
                    assert_eq!(index, bad, "unfused {unfused}");
                }
                other => panic!("expected a divergence, got {other}"),
            }
        }
    }
}
