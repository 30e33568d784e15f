//! End-to-end encrypted inference of a model deeper than the parameters' computation levels: compiled for
//! the TEST_INSECURE_BOOT_N11 bootstrapping preset (2 levels between bootstraps), so the plan bootstraps;
//! keys (with the bootstrapping keys), encryption, the run and decryption in process, compared with the
//! cleartext plan simulator (which treats a bootstrap as the identity) and the f64 reference interpreter.
//! Then the same plan through the built `fhec` binary (keygen, encrypt, run, decrypt) with the keys split
//! between a client and a server directory: eval.keys carries the bootstrapping keys.
//! Release mode only: bootstrapping keys and bootstraps take seconds there and minutes in debug.
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_tests::{fhec, ok};
use std::path::Path;

use fhec_compiler::compile;
use fhec_compiler::testutil::{dense, frames, options};
use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::npy::{read_npy, to_npy_f32};
use fhec_ir::plan::{binary, simulate, CtOp, Plan};
use fhec_ir::{interpret, Graph, Op};
use fhec_runtime::bootstrap::params::TEST_INSECURE_BOOT_N11;
use fhec_runtime::bootstrap::{BootstrapCircuit, BootstrapPreset};
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::files::{
    eval_keys_with_bootstrap_to_bytes, read_container, write_container, EvalKeyFile, FileKind,
};
use fhec_runtime::exec::{
    bootstrap_declaration, encrypt_inputs, generate_keys, key_counts, ExecOptions, PlanDecryptor,
    PlanExecutor, ProgressBar, Schedule,
};

/// x[1,8] -> (dense 8 -> tanh) x 3 -> dense 4: three tanh layers, far deeper than 2 levels.
fn deep_graph() -> Graph {
    let mut g = Graph::new();
    let mut v = g.add_input("x", vec![1, 8]);
    for layer in 0..3u64 {
        let h = dense(&mut g, &format!("fc{layer}"), v, 8, 8, 10 + 2 * layer).unwrap();
        v = g.add_node(&format!("tanh{layer}"), Op::Tanh, &[h]).unwrap();
    }
    let y = dense(&mut g, "head", v, 8, 4, 30).unwrap();
    g.add_output("y", y).unwrap();
    g
}

fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn the_declaration_matches_the_runtime_circuit() {
    let (literal, spec) = bootstrap_declaration(TEST_INSECURE_BOOT_N11).unwrap();
    let preset = BootstrapPreset::named(TEST_INSECURE_BOOT_N11).unwrap();
    assert_eq!(literal, preset.literal);
    let params = Parameters::new(&literal, AllowInsecure::YesForTestsOnly).unwrap();
    let circuit = BootstrapCircuit::new(&params, &preset.boot).unwrap();
    assert_eq!(spec.output_level as usize, circuit.output_level());
    assert_eq!(spec.output_level as usize, preset.compute_levels);
    assert!(bootstrap_declaration("NO_SUCH_PRESET").is_err());
}

/// The deep graph compiled for the TEST_INSECURE_BOOT_N11 preset, as `fhec compile --bootstrap-preset` does.
fn compile_deep(fingerprint: &str) -> (Graph, Plan) {
    let graph = deep_graph();
    let (literal, spec) = bootstrap_declaration(TEST_INSECURE_BOOT_N11).unwrap();
    let mut opts = options("TEST_INSECURE_N12_L8", 10).unwrap();
    opts.params_name = TEST_INSECURE_BOOT_N11.into();
    opts.params = literal;
    opts.bootstrap = Some(spec);
    opts.fingerprint = fingerprint.into();
    let cal = frames(&[1, 8], 32, 11, 1.0).unwrap();
    let out = compile(graph.clone(), opts, cal, None, false).unwrap();
    (graph, out.plan)
}

#[test]
fn bootstrapped_inference_matches_the_interpreter_and_the_simulator() {
    let (graph, plan) = compile_deep("e2e-bootstrap");
    let plan = &plan;
    let boots = plan
        .instrs
        .iter()
        .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
        .count();
    assert!(boots >= 1, "the plan does not bootstrap");

    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let counts = key_counts(plan, &params).unwrap();
    let bar = ProgressBar::hidden();
    let keys = generate_keys(plan, &params, Some(&bar)).unwrap();
    assert!(keys.bootstrap.is_some());
    // The count the keygen report and bar use covers every key made: the bootstrapping circuit's
    // rotations, conjugation, relinearisation and the two encapsulation keys, and the bar reached it.
    assert!(counts.bootstrap_rotations > 0, "{counts:?}");
    assert!(counts.rotations - counts.bootstrap_rotations <= plan.rotations.len());
    assert!(counts.conjugation && counts.relinearization);
    assert_eq!(counts.encapsulation, 2);
    assert_eq!(keys.eval.galois_elements().count(), counts.rotations + 1);
    assert_eq!(bar.position(), counts.total());
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let public = keys.public;
    // Without the encapsulation keys the server refuses the plan.
    assert!(PlanExecutor::new(plan, &params, keys.eval.clone()).is_err());
    // The server on the key file (as `fhec run` and `fhec infer` do): the bootstrapping keys resident,
    // the plan's other rotation keys read at first use and dropped after the last.
    let file =
        eval_keys_with_bootstrap_to_bytes(plan, &params, &keys.eval, keys.bootstrap.as_ref());
    let lazy = PlanExecutor::from_key_file(
        plan,
        &params,
        EvalKeyFile::from_bytes(file, plan, &params, "eval.keys").unwrap(),
    )
    .unwrap();
    let executor = PlanExecutor::with_bootstrap(plan, &params, keys.eval, keys.bootstrap).unwrap();
    let test = frames(&[1, 8], 2, 999, 1.0).unwrap();
    let mut worst_vs_sim = 0.0f64;
    let mut worst_vs_ref = 0.0f64;
    for f in &test {
        let x = f[0].data.clone();
        let cts = encrypt_inputs(plan, &params, &public, std::slice::from_ref(&x)).unwrap();
        let run = executor.run(cts.clone(), &ExecOptions::default()).unwrap();
        assert_eq!(
            run.stats.bootstraps, boots,
            "every Bootstrap instruction is counted"
        );
        // The parallel schedule gives the same ciphertexts (every operation, bootstrapping included,
        // is deterministic given its operands).
        let parallel = executor
            .run(
                cts.clone(),
                &ExecOptions {
                    schedule: Schedule::Parallel { width: 2 },
                    ..ExecOptions::default()
                },
            )
            .unwrap();
        assert!(parallel.outputs == run.outputs, "the parallel run differs");
        // Key liveness changes what is held, not what is computed: bit-identical ciphertexts.
        for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
            let from_file = lazy
                .run(
                    cts.clone(),
                    &ExecOptions {
                        schedule,
                        ..ExecOptions::default()
                    },
                )
                .unwrap();
            assert!(
                from_file.outputs == run.outputs,
                "{schedule:?} from the key file differs"
            );
            let s = &from_file.stats;
            assert!(
                s.resident_key_bytes > 0 && s.resident_key_bytes <= run.stats.resident_key_bytes
            );
            eprintln!(
                "{schedule:?} from the key file: {} keys loaded, at most {} held ({} bytes), resident {} of {} bytes",
                s.key_loads, s.peak_window_keys, s.peak_window_key_bytes, s.resident_key_bytes,
                run.stats.resident_key_bytes
            );
        }
        let got = decryptor
            .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
            .unwrap();
        let sim = simulate(plan, std::slice::from_ref(&x)).unwrap();
        let reference = interpret(&graph, f).unwrap();
        worst_vs_sim = worst_vs_sim.max(max_abs(&got, &sim.outputs[0]));
        worst_vs_ref = worst_vs_ref.max(max_abs(&got, &reference[0].data));
    }
    eprintln!(
        "{boots} bootstraps; decrypted vs simulated {worst_vs_sim:e}, vs reference {worst_vs_ref:e}"
    );
    // Each bootstrap at N = 2^11 refreshes to ~20 bits (runtime/tests/bootstrap_refresh.rs: >= 20 bits
    // mean); the errors pass through layers of gain ~1.5 and tanh slopes <= 1. Measured 2.5e-7 (2^-22)
    // with 9 bootstraps; 2^-16 leaves room for unlucky noise.
    assert!(
        worst_vs_sim < 2f64.powi(-16),
        "decrypted vs simulated: {worst_vs_sim:e}"
    );
    // The tanh approximations at 2^-10 dominate the error against f64 (measured 1.3e-3 over three
    // layers); encryption and bootstrapping add at most the 2^-16 above.
    assert!(
        worst_vs_ref < 5e-3,
        "decrypted vs reference: {worst_vs_ref:e}"
    );
}

// ---- the split commands through the built binary ----

#[test]
fn bootstrapping_plan_through_the_split_commands() {
    let root = std::env::temp_dir().join(format!("fhec-e2e-boot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (client, server) = (root.join("client"), root.join("server"));
    std::fs::create_dir_all(&server).unwrap();
    let s = |p: &Path| p.display().to_string();
    let (graph, plan) = compile_deep("e2e-bootstrap-split");
    assert!(plan
        .instrs
        .iter()
        .any(|i| matches!(i.op, CtOp::Bootstrap { .. })));
    let plan_file = s(&root.join("deep.fhecplan"));
    std::fs::write(&plan_file, binary::to_bytes(&plan).unwrap()).unwrap();

    let keygen = ok(&fhec(&[
        "keygen",
        &plan_file,
        "--out",
        &s(&client),
        "--allow-insecure",
    ]));
    assert!(keygen.contains("bootstrapping"), "{keygen}");
    eprintln!("{}", keygen.trim());
    // The server receives the evaluation keys (with the bootstrapping keys) only.
    std::fs::rename(client.join("eval.keys"), server.join("eval.keys")).unwrap();

    let frame = frames(&[1, 8], 1, 4243, 1.0).unwrap().remove(0);
    let npy = root.join("frame.npy");
    std::fs::write(&npy, to_npy_f32(&frame[0])).unwrap();
    let in_ct = s(&root.join("in.ct"));
    let out_ct = s(&server.join("out.ct"));
    let out_npy = s(&client.join("out.npy"));
    ok(&fhec(&[
        "encrypt",
        &plan_file,
        "--public-key",
        &s(&client.join("public.key")),
        "--input",
        &s(&npy),
        "-o",
        &in_ct,
        "--allow-insecure",
    ]));
    let run = |keys: &Path, out: &str| {
        fhec(&[
            "run",
            &plan_file,
            "--eval-keys",
            &s(keys),
            "--input",
            &in_ct,
            "-o",
            out,
            "--allow-insecure",
            "--json",
        ])
    };
    let stats: serde_json::Value =
        serde_json::from_str(ok(&run(&server.join("eval.keys"), &out_ct)).trim()).unwrap();
    let boots = stats["bootstraps"].as_u64().unwrap();
    assert!(boots >= 1, "{stats}");
    ok(&fhec(&[
        "decrypt",
        &plan_file,
        "--secret-key",
        &s(&client.join("secret.key")),
        "--input",
        &out_ct,
        "-o",
        &out_npy,
        "--allow-insecure",
    ]));
    let got = read_npy(Path::new(&out_npy)).unwrap();
    let x = frame[0].data.clone();
    let sim = simulate(&plan, std::slice::from_ref(&x)).unwrap();
    let reference = interpret(&graph, &frame).unwrap();
    assert_eq!(got.shape, reference[0].shape);
    let vs_sim = max_abs(&got.data, &sim.outputs[0]);
    let vs_ref = max_abs(&got.data, &reference[0].data);
    eprintln!(
        "binary: {boots} bootstraps; decrypted vs simulated {vs_sim:e}, vs reference {vs_ref:e}"
    );
    // The in-process bound (2^-16, bootstrapping noise) plus float32 rounding of the output file
    // (|y| < 4, so < 2^-22).
    assert!(
        vs_sim < 2f64.powi(-16),
        "split commands vs simulated: {vs_sim:e}"
    );
    // The tanh approximations dominate, as in process.
    assert!(vs_ref < 5e-3, "split commands vs reference: {vs_ref:e}");

    // An eval.keys without the bootstrapping section (the layout before it existed) is refused with
    // a message saying what to do, and nothing is written.
    let full = std::fs::read(server.join("eval.keys")).unwrap();
    let groups = read_container(&full, FileKind::EvaluationKeys, &plan, "eval.keys").unwrap();
    assert_eq!(groups.len(), 2, "evaluation keys, then bootstrapping keys");
    let old = root.join("old-eval.keys");
    std::fs::write(
        &old,
        write_container(FileKind::EvaluationKeys, &plan, &groups[..1]),
    )
    .unwrap();
    let never = s(&root.join("never.ct"));
    let o = run(&old, &never);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("no bootstrapping keys") && stderr.contains("fhec keygen"),
        "{stderr}"
    );
    // A truncated file is refused too.
    let cut = root.join("cut-eval.keys");
    std::fs::write(&cut, &full[..full.len() - 1000]).unwrap();
    let o = run(&cut, &never);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!Path::new(&never).exists());
    let _ = std::fs::remove_dir_all(&root);
}
