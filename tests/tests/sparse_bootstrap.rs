//! Sparse-slot bootstraps: a value whose slots repeat every p slots refreshed by the circuit of n >= p
//! slots (docs/compiler.md, "Sparse-slot bootstraps"), at the N = 2^11 test presets.
//! - the simulator's sparse EvalMod model (`simulate::sparse_evalmod_model`) against the runtime's
//!   sparse bootstrap, on messages large enough for the systematic error to stand above the noise;
//! - the verifier refuses a sparse bootstrap of a value whose proven period does not divide its slots;
//! - the compiler names sparse slot counts for short values, and the plan runs encrypted with them.
//!
//! Release mode only: bootstrapping keys and bootstraps take seconds there and minutes in debug.
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_compiler::compile;
use fhec_compiler::testutil::{dense, frames, options};
use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::plan::{simulate, verify, CtOp, Plan, PlanError, C64};
use fhec_ir::{interpret, Graph};
use fhec_runtime::bootstrap::params::{TEST_INSECURE_BOOT_N11, TEST_INSECURE_BOOT_N11_SPARSE};
use fhec_runtime::bootstrap::{
    generate_keys as boot_keys, BootstrapCircuit, BootstrapPreset, Bootstrapper,
};
use fhec_runtime::ckks::{Decryptor, Encoder, Encryptor, KeyGenerator, Parameters};

/// The sparse model against the runtime's sparse circuit (TEST_INSECURE_BOOT_N11_SPARSE: 32 slots of
/// N = 2^11, the same polynomial as a 1024-slot vector of period 32). A constant message puts all of
/// itself into one coefficient, so EvalMod's quintic error 117 (t / q_0)^4 t dominates from |m| ~ 8
/// on; the model must hold to 2x where it exceeds the bootstrap's noise by 10x.
#[test]
fn the_sparse_evalmod_model_matches_the_runtime_bootstrap() {
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11_SPARSE).unwrap();
    let params = Parameters::new(&preset.literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    let mut keygen = KeyGenerator::new(&params).unwrap();
    let pk = keygen.public_key();
    let keys = boot_keys(&circuit, &mut keygen, &[], false).unwrap();
    let boot = Bootstrapper::new(circuit, keys).unwrap();
    let encoder = Encoder::new(&params);
    let mut enc = Encryptor::new(&params, pk).unwrap();
    let dec = Decryptor::new(keygen.into_secret_key()).unwrap();
    let slots = 1usize << preset.boot.log_slots;
    let full = params.n() / 2;
    let log_scale = params.default_scale().log2();
    let log_q0 = f64::from(preset.literal.log_q[0]);
    let mut checked = 0;
    for m in [4.0, 8.0, 16.0, 32.0] {
        let x: Vec<f64> = (0..slots).map(|i| m * (1.0 + 0.01 * i as f64)).collect();
        let pt = encoder
            .encode_real(&x, slots, 0, params.default_scale())
            .unwrap();
        let out = boot.bootstrap(&enc.encrypt(&pt).unwrap()).unwrap();
        let got = encoder.decode_real(&dec.decrypt(&out).unwrap()).unwrap();
        let measured = got.iter().zip(&x).map(|(g, w)| (g - w).abs()).sum::<f64>() / slots as f64;
        // The plan's view: the block replicated over the full slot count.
        let z: Vec<C64> = (0..full).map(|s| C64::real(x[s % slots])).collect();
        let model = simulate::sparse_evalmod_model(&z, slots, log_scale, log_q0);
        let predicted = model
            .iter()
            .zip(&z)
            .map(|(p, w)| (p.re - w.re).abs())
            .sum::<f64>()
            / full as f64;
        // Replicated: every block of the model's output is the first.
        for s in 0..full {
            assert!((model[s].re - model[s % slots].re).abs() < 1e-12 * m);
        }
        eprintln!("m {m}: measured {measured:.3e}, predicted {predicted:.3e}");
        // The sparse circuit's noise is ~2^-25 relative at |m| <= 1 (docs/bootstrapping.md), so
        // ~3e-8 m here: compare only where the model is 10x above it.
        if predicted > 3e-7 * m {
            assert!(
                measured > predicted / 2.0 && measured < predicted * 2.0,
                "m {m}: measured {measured:e} vs predicted {predicted:e}"
            );
            checked += 1;
        }
    }
    assert!(
        checked >= 2,
        "the systematic error never stood above the noise"
    );
}

/// x[1,8] -> 6 x dense 8 -> dense 4: seven products where TEST_INSECURE_BOOT_N11 has 2 levels between
/// bootstraps, so dense outputs (flat, period 8 of the 1024 slots) are refreshed.
fn linear_graph() -> Graph {
    linear_graph_of(6)
}

/// x[1,8] -> `layers` x dense 8 -> dense 4.
fn linear_graph_of(layers: u64) -> Graph {
    let mut g = Graph::new();
    let mut v = g.add_input("x", vec![1, 8]);
    for layer in 0..layers {
        v = dense(&mut g, &format!("fc{layer}"), v, 8, 8, 3 + 2 * layer).unwrap();
    }
    let y = dense(&mut g, "head", v, 8, 4, 31).unwrap();
    g.add_output("y", y).unwrap();
    g
}

/// The graph compiled for TEST_INSECURE_BOOT_N11, as `fhec compile --bootstrap-preset` does.
fn compile_linear() -> (Graph, Plan) {
    compile_linear_of(6)
}

/// [`linear_graph_of`] compiled for TEST_INSECURE_BOOT_N11.
fn compile_linear_of(layers: u64) -> (Graph, Plan) {
    let graph = linear_graph_of(layers);
    let (literal, spec) =
        fhec_runtime::exec::bootstrap_declaration(TEST_INSECURE_BOOT_N11).unwrap();
    let mut opts = options("TEST_INSECURE_N12_L8", 10).unwrap();
    opts.params_name = TEST_INSECURE_BOOT_N11.into();
    opts.params = literal;
    opts.bootstrap = Some(spec);
    let cal = frames(&[1, 8], 16, 21, 1.0).unwrap();
    let out = compile(graph.clone(), opts, cal, None, false).unwrap();
    (graph, out.plan)
}

fn sparse_bootstraps(plan: &Plan) -> Vec<usize> {
    plan.instrs
        .iter()
        .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
        .filter_map(|i| i.op.bootstrap_slots())
        .collect()
}

#[test]
fn the_compiler_names_the_smallest_slot_count_and_the_verifier_checks_it() {
    let (_, compiled) = compile_linear();
    let named = sparse_bootstraps(&compiled);
    let boots = compiled
        .instrs
        .iter()
        .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
        .count();
    assert!(boots > 0, "the plan does not bootstrap");
    if fhec_compiler::bootstrap_cost::RUNTIME_RUNS_SPARSE {
        // Every refreshed value is a dense layer's output, period 8: the smallest circuit, 2^4.
        assert_eq!(
            named,
            vec![16; boots],
            "every bootstrap sparse over 16 slots"
        );
    } else {
        assert!(
            named.is_empty(),
            "slot counts named before the runtime runs them: {named:?}"
        );
    }
    // The verifier and the formats on a plan whose bootstraps name 16 slots (what the compiler emits
    // once the runtime runs them).
    let mut plan = compiled.clone();
    for ins in &mut plan.instrs {
        if let CtOp::Bootstrap { x, .. } = ins.op {
            ins.op = CtOp::bootstrap_over(x, Some(16));
        }
    }
    let sparse = sparse_bootstraps(&plan);
    assert_eq!(sparse.len(), boots);
    verify(&plan).unwrap();
    // The same plan through the binary container and JSON keeps the slot counts.
    let bytes = fhec_ir::plan::binary::to_bytes(&plan).unwrap();
    let back = fhec_ir::plan::binary::from_bytes(&bytes).unwrap();
    assert_eq!(sparse_bootstraps(&back), sparse);
    let json = plan.to_json().unwrap();
    assert_eq!(sparse_bootstraps(&Plan::from_json(&json).unwrap()), sparse);
    // A plan without the field (as written before it existed) reads as full-slot bootstraps.
    let old = json.replace("\"slots\": 16", "\"slots_dropped\": 16");
    let old = Plan::from_json(&old).unwrap();
    assert!(sparse_bootstraps(&old).is_empty());
    verify(&old).unwrap();

    let boot_at = plan
        .instrs
        .iter()
        .position(|i| i.op.bootstrap_slots().is_some())
        .unwrap();
    let CtOp::Bootstrap { x, .. } = plan.instrs[boot_at].op else {
        unreachable!()
    };
    // 8 slots would do for a period-8 value too; 4 would mix distinct slots in the trace.
    let mut fewer = plan.clone();
    fewer.instrs[boot_at].op = CtOp::bootstrap_over(x, Some(8));
    verify(&fewer).unwrap();
    let mut wrong = plan.clone();
    wrong.instrs[boot_at].op = CtOp::bootstrap_over(x, Some(4));
    match verify(&wrong) {
        Err(PlanError::SparseBootstrapPeriod { slots, period, .. }) => {
            assert_eq!((slots, period), (4, 8));
        }
        other => panic!("expected SparseBootstrapPeriod, got {other:?}"),
    }
    let mut odd = plan.clone();
    odd.instrs[boot_at].op = CtOp::bootstrap_over(x, Some(24));
    assert!(matches!(
        verify(&odd),
        Err(PlanError::BootstrapSlots { slots: 24, .. })
    ));
    // The simulator applies the sparse model to that bootstrap: outputs agree with the reference.
    let x0 = frames(&[1, 8], 1, 5, 1.0).unwrap();
    let sim = simulate(&plan, &[x0[0][0].data.clone()]).unwrap();
    let want = interpret(&linear_graph(), &x0[0]).unwrap();
    let err = sim.outputs[0]
        .iter()
        .zip(&want[0].data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    // Dense layers only: the simulated error is EvalMod's systematic one, ~1e-9 at |m| <= 1.
    assert!(err < 1e-6, "simulated vs reference {err:e}");
}

/// The linear plan encrypted end to end (keygen for every circuit, the executor's sparse-slot
/// bootstraps), against the f64 reference interpreter and the simulator.
#[test]
fn a_plan_with_sparse_bootstraps_runs_encrypted_within_its_bound() {
    use fhec_runtime::exec::{
        encrypt_inputs, generate_keys, ExecOptions, PlanDecryptor, PlanExecutor,
    };
    let (graph, plan) = compile_linear();
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(&plan, &params, None).unwrap();
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let executor = PlanExecutor::with_bootstrap(&plan, &params, keys.eval, keys.bootstrap).unwrap();
    let boots = plan
        .instrs
        .iter()
        .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
        .count();
    let mut worst_ref = 0.0f64;
    let mut worst_sim = 0.0f64;
    for f in &frames(&[1, 8], 2, 77, 1.0).unwrap() {
        let x = f[0].data.clone();
        let cts = encrypt_inputs(&plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
        let run = executor.run(cts, &ExecOptions::default()).unwrap();
        assert_eq!(run.stats.bootstraps, boots);
        let got = decryptor
            .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
            .unwrap();
        let want = interpret(&graph, f).unwrap();
        let sim = simulate(&plan, std::slice::from_ref(&x)).unwrap();
        let d = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max)
        };
        worst_ref = worst_ref.max(d(&got, &want[0].data));
        worst_sim = worst_sim.max(d(&got, &sim.outputs[0]));
    }
    eprintln!("{boots} bootstraps ({:?} sparse): decrypted vs reference {worst_ref:e}, vs simulated {worst_sim:e}", sparse_bootstraps(&plan));
    // Seven dense layers on |x| <= 1: the plan refreshes one value (period 8) over 16 slots, whose
    // noise is ~2^-25 of its magnitude at N = 2^11, plus a fresh-noise-sized rounding per level (~1e-8
    // at 2^40); measured 3.3e-9. 1e-6 leaves a 300x margin for other keys and frames; a wrong circuit,
    // a wrong view or a missing replication errs by O(1).
    assert!(worst_ref < 1e-6, "decrypted vs reference {worst_ref:e}");
    assert!(worst_sim < 1e-6, "decrypted vs simulated {worst_sim:e}");
}

/// A plan whose first refreshes are full-slot and the later ones sparse (two circuit phases), run by
/// the server on its key file: it holds one phase's bootstrapping keys at a time (the full circuit's,
/// then, swapped in after the last full bootstrap, the sparse circuit's), and computes the same
/// ciphertexts, bit for bit, as the executor holding every key, in order and in parallel, frame after
/// frame.
#[test]
fn a_key_file_server_holds_one_circuit_phase_of_keys_at_a_time() {
    use fhec_runtime::exec::files::{eval_keys_with_bootstrap_to_bytes, EvalKeyFile};
    use fhec_runtime::exec::{
        encrypt_inputs, generate_keys, key_memory, key_window_loads, ExecOptions, PlanDecryptor,
        PlanExecutor, Schedule,
    };
    // 16 dense layers: several refreshes (2 levels each at TEST_INSECURE_BOOT_N11).
    let (graph, mut plan) = compile_linear_of(16);
    let boots: Vec<usize> = plan
        .instrs
        .iter()
        .enumerate()
        .filter(|(_, i)| matches!(i.op, CtOp::Bootstrap { .. }))
        .map(|(k, _)| k)
        .collect();
    assert!(boots.len() >= 2, "{} bootstraps", boots.len());
    // The first half refreshed by the full circuit (correct for any value, periodic or not).
    for &k in &boots[..boots.len() / 2] {
        if let CtOp::Bootstrap { x, .. } = plan.instrs[k].op {
            plan.instrs[k].op = CtOp::bootstrap(x);
        }
    }
    verify(&plan).unwrap();
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let set = fhec_runtime::exec::bootstraps::PlanBootstraps::new(&plan, &params)
        .unwrap()
        .unwrap();
    let phases: Vec<Vec<usize>> = set.phases().iter().map(|p| p.slots.clone()).collect();
    assert_eq!(phases, vec![vec![1024], vec![16]]);
    // The sparse circuit needs keys the full one does not (its trace), and the other way round.
    let (full, sparse) = (set.phase_rotations(0), set.phase_rotations(1));
    assert!(sparse.iter().any(|k| !full.contains(k)) && full.iter().any(|k| !sparse.contains(k)));
    // Each phase's engine keys: its circuits' rotations, relinearisation and conjugation.
    let engine_keys = |rotations: &[i64]| -> std::collections::HashSet<u64> {
        let n = params.n();
        rotations
            .iter()
            .map(|&k| fhec_runtime::ring::automorphism::galois_element_for_rotation(k, n))
            .chain([0, 2 * n as u64 - 1])
            .collect()
    };
    let (full_keys, sparse_keys) = (engine_keys(&full), engine_keys(&sparse));
    let shared = full_keys.intersection(&sparse_keys).count();
    assert!(shared >= 3, "the circuits share {shared} keys");

    let keys = generate_keys(&plan, &params, None).unwrap();
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let switch_back = keys.bootstrap.as_ref().unwrap().switch_back_bytes();
    let bytes =
        eval_keys_with_bootstrap_to_bytes(&plan, &params, &keys.eval, keys.bootstrap.as_ref());
    let lazy = PlanExecutor::from_key_file(
        &plan,
        &params,
        EvalKeyFile::from_bytes(bytes, &plan, &params, "eval.keys").unwrap(),
    )
    .unwrap();
    let memory = key_memory(&plan, &params).unwrap();
    let all = PlanExecutor::with_bootstrap(&plan, &params, keys.eval, keys.bootstrap).unwrap();
    let mut swaps = Vec::new();
    let mut swap_keys = Vec::new();
    for (f, frame) in frames(&[1, 8], 2, 31, 1.0).unwrap().iter().enumerate() {
        let x = frame[0].data.clone();
        let cts = encrypt_inputs(&plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
        let every_key = all.run(cts.clone(), &ExecOptions::default()).unwrap();
        assert_eq!(every_key.stats.circuit_key_swaps, 0, "in memory: no swap");
        for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
            let options = ExecOptions {
                schedule,
                ..ExecOptions::default()
            };
            let run = lazy.run(cts.clone(), &options).unwrap();
            assert!(
                run.outputs == every_key.outputs,
                "frame {f}, {schedule:?}: the key-file run differs from the one holding every key"
            );
            let s = &run.stats;
            // The largest phase's keys, exactly as predicted (the prediction adds the switch back
            // from the sparse secret, which the run counts with the encapsulation keys).
            assert_eq!(
                s.resident_key_bytes + switch_back,
                memory.resident_bytes,
                "{s:?}"
            );
            assert!(
                s.resident_key_bytes < every_key.stats.resident_key_bytes,
                "one phase's keys ({}) are fewer than every circuit's ({})",
                s.resident_key_bytes,
                every_key.stats.resident_key_bytes
            );
            if schedule == Schedule::Sequential {
                // In order the window does what `key_window_loads` predicts, phases included.
                let predicted = key_window_loads(&plan, &params, None).unwrap();
                assert_eq!(s.key_loads, predicted.loads, "{s:?}");
                assert_eq!(s.peak_window_key_bytes, predicted.peak_bytes, "{s:?}");
            }
            swaps.push(s.circuit_key_swaps);
            swap_keys.push((s.circuit_keys_kept, s.circuit_keys_read));
        }
        let got = decryptor
            .decrypt_tensor(&plan.outputs[0], &every_key.outputs[0])
            .unwrap();
        let want = interpret(&graph, frame).unwrap();
        let err = got
            .iter()
            .zip(&want[0].data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        // As the all-sparse plan above (1e-6, 300x the measured error); the full circuit's refreshes
        // are as precise at |m| <= 1.
        assert!(err < 1e-6, "frame {f}: decrypted vs reference {err:e}");
    }
    // The first run swaps once (into the sparse phase); every later run swaps back to the full
    // circuit's keys at its start, then into the sparse phase.
    assert_eq!(swaps, vec![1, 2, 2, 2]);
    // A swap keeps what both phases use and reads only the rest: every incoming key is one or the
    // other, the new circuit's own keys are read, and at most the shared ones are kept (a shared key
    // held below the incoming phase's level is read again).
    let (into_sparse, into_full) = (sparse_keys.len(), full_keys.len());
    for (run, &(kept, read)) in swap_keys.iter().enumerate() {
        let incoming = if run == 0 {
            into_sparse
        } else {
            into_sparse + into_full
        };
        assert_eq!(kept + read, incoming, "run {run}: kept {kept}, read {read}");
        let swaps_in = if run == 0 { 1 } else { 2 };
        assert!(
            kept >= swaps_in && kept <= swaps_in * shared,
            "run {run}: kept {kept}"
        );
    }
}
