//! End-to-end encrypted inference of a small model: compiled by fhec-compiler, executed on CKKS
//! ciphertexts by the runtime's plan executor, decrypted and compared with the f64 reference interpreter
//! and the cleartext plan simulator; then the same through the built `fhec` binary with the keys split
//! between a client and a server directory. Uses the TEST_INSECURE_N12_L8 parameters for speed (the
//! secure run is the benchmark's, bench/navigation/run.sh). Release mode only: key generation and the run
//! take seconds there and minutes in debug.
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use std::path::{Path, PathBuf};
use std::process::Output;

use fhec_tests::{fhec, ok};

use fhec_compiler::testutil::{dense, frames, options};
use fhec_compiler::{compile, CompileOutput};
use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::npy::{read_npy, to_npy_f32};
use fhec_ir::plan::{binary, simulate, Plan};
use fhec_ir::{interpret, Graph, Op};
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::files::{eval_keys_to_bytes, EvalKeyFile};
use fhec_runtime::exec::{
    encrypt_inputs, generate_keys, key_memory, key_window_loads, ExecOptions, PlanDecryptor,
    PlanExecutor, Schedule,
};

const PRESET: &str = "TEST_INSECURE_N12_L8";

/// x[1,8] -> dense 16 -> tanh -> dense 4: the small model (a tanh policy head).
fn small_graph() -> Graph {
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 8]);
    let h = dense(&mut g, "fc1", x, 8, 16, 1).unwrap();
    let t = g.add_node("tanh1", Op::Tanh, &[h]).unwrap();
    let y = dense(&mut g, "fc2", t, 16, 4, 3).unwrap();
    g.add_output("y", y).unwrap();
    g
}

fn compile_small(fingerprint: &str) -> (Graph, CompileOutput) {
    let g = small_graph();
    let mut opts = options(PRESET, 10).unwrap();
    opts.fingerprint = fingerprint.into();
    let cal = frames(&[1, 8], 32, 11, 1.0).unwrap();
    let out = compile(g.clone(), opts, cal, None, false).unwrap();
    (g, out)
}

fn max_abs(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn encrypted_inference_matches_the_interpreter_and_the_simulator() {
    let (graph, out) = compile_small("e2e-a");
    let plan = &out.plan;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let public = keys.public;
    // The server side gets only the evaluation keys.
    let executor = PlanExecutor::new(plan, &params, keys.eval).unwrap();
    let test = frames(&[1, 8], 4, 999, 1.0).unwrap();
    let mut worst_vs_sim = 0.0f64;
    let mut worst_vs_ref = 0.0f64;
    for f in &test {
        let x = f[0].data.clone();
        let cts = encrypt_inputs(plan, &params, &public, std::slice::from_ref(&x)).unwrap();
        let run = executor
            .run(
                cts,
                &ExecOptions {
                    keep_blocks: true,
                    ..ExecOptions::default()
                },
            )
            .unwrap();
        let got = decryptor
            .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
            .unwrap();
        // Additions whose operands' true scales drifted apart are relabelled; at N = 2^12 the 40-bit
        // primes lie within ~2e-6 of 2^40 (relative), so a relabel changes a value by far less than 1e-4.
        assert!(run.stats.max_alignment_rel < 1e-4, "{:?}", run.stats);
        let sim = simulate(plan, std::slice::from_ref(&x)).unwrap();
        let reference = interpret(&graph, f).unwrap();
        worst_vs_sim = worst_vs_sim.max(max_abs(&got, &sim.outputs[0]));
        worst_vs_ref = worst_vs_ref.max(max_abs(&got, &reference[0].data));
        for ((marker, cts), (_, sim_block)) in plan.blocks.iter().zip(&run.blocks).zip(&sim.blocks)
        {
            let b = decryptor.decrypt_tensor(&marker.tensor, cts).unwrap();
            worst_vs_sim = worst_vs_sim.max(max_abs(&b, sim_block));
        }
    }
    // Encryption noise only (same op semantics as the simulator): scale 2^40 at N = 2^12 leaves about
    // 2^-25 after a handful of rescales and key switches; 2^-16 (1.5e-5) is a loose bound in bits.
    assert!(
        worst_vs_sim < 2f64.powi(-16),
        "decrypted vs simulated: {worst_vs_sim:e}"
    );
    // The approximations (degree-15 tanh at 2^-10) dominate: the compiler's own test bounds the simulated
    // plan's error by 5e-3, and encryption adds at most the 2^-16 above.
    assert!(
        worst_vs_ref < 5e-3,
        "decrypted vs reference: {worst_vs_ref:e}"
    );
}

/// Key liveness: the server reading each rotation key from the key file at first use and dropping it
/// after the last computes exactly the ciphertexts of the server holding every key, in order and in
/// parallel, and holds no more keys at once than `key_memory` predicts.
#[test]
fn lazily_loaded_keys_give_the_same_ciphertexts_as_keys_held_throughout() {
    let (_, out) = compile_small("e2e-lazy");
    let plan = &out.plan;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let file_bytes = eval_keys_to_bytes(plan, &keys.eval);
    let window_keys = keys.eval.galois_elements().count();
    let eager = PlanExecutor::new(plan, &params, keys.eval).unwrap();
    let lazy = PlanExecutor::from_key_file(
        plan,
        &params,
        EvalKeyFile::from_bytes(file_bytes, plan, &params, "eval.keys").unwrap(),
    )
    .unwrap();
    let x = frames(&[1, 8], 1, 31, 1.0).unwrap().remove(0)[0]
        .data
        .clone();
    let cts = encrypt_inputs(plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let want = eager.run(cts.clone(), &ExecOptions::default()).unwrap();
    let predicted = key_memory(plan, &params).unwrap();
    assert!(window_keys > 1, "the plan rotates with {window_keys} keys");
    assert!(predicted.peak_window_keys <= window_keys, "{predicted:?}");
    for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
        let got = lazy
            .run(
                cts.clone(),
                &ExecOptions {
                    schedule,
                    ..ExecOptions::default()
                },
            )
            .unwrap();
        assert!(got.outputs == want.outputs, "{schedule:?}: outputs differ");
        let s = &got.stats;
        // No bootstrapping, no conjugation: every rotation key is a window key, read once per run;
        // only the relinearisation key stays resident.
        assert_eq!(s.key_loads, window_keys, "{s:?}");
        assert_eq!(
            s.resident_key_bytes + predicted.all_window_bytes,
            want.stats.resident_key_bytes,
            "{s:?} {predicted:?}"
        );
        assert_eq!(s.resident_key_bytes, predicted.resident_bytes, "{s:?}");
        // The window never holds more than the in-order liveness bound.
        assert!(
            s.peak_window_keys <= predicted.peak_window_keys,
            "{s:?} {predicted:?}"
        );
        assert!(
            s.peak_window_key_bytes <= predicted.peak_window_bytes,
            "{s:?} {predicted:?}"
        );
        eprintln!(
            "{schedule:?}: {} keys, at most {} held at once (predicted {})",
            s.key_loads, s.peak_window_keys, predicted.peak_window_keys
        );
    }
    // Eager holds them all from the start.
    assert_eq!(want.stats.key_loads, 0);
}

/// A byte budget on the key window: keys beyond it are dropped (the one used furthest in the future
/// first) and read again at their next use. Every budget, down to zero (only the running batch's keys
/// held), gives the ciphertexts of the server holding every key, in order and in parallel; each early
/// drop costs exactly one more load; a tighter budget holds fewer key bytes at once.
#[test]
fn a_key_window_budget_gives_the_same_ciphertexts_and_holds_fewer_keys() {
    let (_, out) = compile_small("e2e-window-budget");
    let plan = &out.plan;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let file_bytes = eval_keys_to_bytes(plan, &keys.eval);
    let window_keys = keys.eval.galois_elements().count();
    let eager = PlanExecutor::new(plan, &params, keys.eval).unwrap();
    let lazy = PlanExecutor::from_key_file(
        plan,
        &params,
        EvalKeyFile::from_bytes(file_bytes, plan, &params, "eval.keys").unwrap(),
    )
    .unwrap();
    let x = frames(&[1, 8], 1, 37, 1.0).unwrap().remove(0)[0]
        .data
        .clone();
    let cts = encrypt_inputs(plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let want = eager.run(cts.clone(), &ExecOptions::default()).unwrap();
    let run = |schedule: Schedule, budget: Option<u64>| {
        lazy.run(
            cts.clone(),
            &ExecOptions {
                schedule,
                key_window_bytes: budget,
                ..ExecOptions::default()
            },
        )
        .unwrap()
    };
    for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
        let free = run(schedule, None);
        assert_eq!(free.stats.key_evictions, 0);
        let unbounded = free.stats.peak_window_key_bytes;
        let half = run(schedule, Some(unbounded / 2));
        let none = run(schedule, Some(0));
        for (name, r) in [("no budget", &free), ("half", &half), ("zero", &none)] {
            assert!(
                r.outputs == want.outputs,
                "{schedule:?}, {name}: outputs differ"
            );
            let s = &r.stats;
            assert_eq!(
                s.key_loads,
                window_keys + s.key_evictions,
                "{schedule:?}, {name}: {s:?}"
            );
        }
        assert!(none.stats.key_evictions > 0, "{:?}", none.stats);
        if schedule == Schedule::Sequential {
            // In order the run does exactly what `key_window_loads` predicts from the plan.
            for (budget, r) in [
                (None, &free),
                (Some(unbounded / 2), &half),
                (Some(0), &none),
            ] {
                let predicted = key_window_loads(plan, &params, budget).unwrap();
                assert_eq!(predicted.loads, r.stats.key_loads, "{budget:?}");
                assert_eq!(predicted.evictions, r.stats.key_evictions, "{budget:?}");
                assert_eq!(
                    predicted.peak_bytes, r.stats.peak_window_key_bytes,
                    "{budget:?}"
                );
            }
        }
        assert!(
            none.stats.peak_window_key_bytes < unbounded,
            "{schedule:?}: {:?}",
            none.stats
        );
        assert!(
            half.stats.peak_window_key_bytes <= unbounded,
            "{:?}",
            half.stats
        );
        eprintln!(
            "{schedule:?}: window peak {unbounded} B unbounded, {} B at half ({} early drops), {} B at \
             zero ({} early drops)",
            half.stats.peak_window_key_bytes,
            half.stats.key_evictions,
            none.stats.peak_window_key_bytes,
            none.stats.key_evictions
        );
    }
}

/// The parallel schedule's bound is in bytes: with no room beyond what the oldest instruction needs it
/// runs one instruction at a time, with its default room (twice the in-order peak) it runs chains at
/// once and stays within it, and every limit gives the in-order ciphertexts.
#[test]
fn the_live_memory_limit_bounds_the_parallel_schedule_in_bytes() {
    let literal = Parameters::preset(PRESET, AllowInsecure::YesForTestsOnly)
        .unwrap()
        .literal()
        .clone();
    let plan = fhec_runtime::exec::synthetic::independent_chains(literal, 6, 2, "e2e-bytes");
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(&plan, &params, None).unwrap();
    let x: Vec<f64> = (0..plan.inputs[0].shape.iter().product::<usize>())
        .map(|i| ((i * 7) % 11) as f64 / 16.0 - 0.3)
        .collect();
    let cts = encrypt_inputs(&plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let exec = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    let run = |limit: Option<u64>| {
        exec.run(
            cts.clone(),
            &ExecOptions {
                schedule: Schedule::Parallel { width: 4 },
                live_bytes_limit: limit,
                ..ExecOptions::default()
            },
        )
        .unwrap()
    };
    let in_order = exec.run(cts.clone(), &ExecOptions::default()).unwrap();
    let seq = in_order.stats.sequential_peak_live_bytes;
    // In order, the executor's byte count is the plan's (both count results at the plan's levels).
    assert_eq!(in_order.stats.peak_live_bytes, seq);
    let tight = run(Some(0));
    assert_eq!(tight.stats.widest_batch, 1, "{:?}", tight.stats);
    assert_eq!(tight.stats.peak_live_bytes, seq);
    let roomy = run(None);
    assert!(roomy.stats.widest_batch > 1, "{:?}", roomy.stats);
    // A batch joins only within the limit; the oldest instruction's own results may add one hoist
    // group beyond it (the synthetic chains rotate by 3 steps: 4 two-polynomial ciphertexts at most at
    // the top level).
    let one = 4 * 2 * (params.max_level() as u64 + 1) * params.n() as u64 * 8;
    assert!(
        roomy.stats.peak_live_bytes <= 2 * seq + one,
        "{:?}",
        roomy.stats
    );
    let mid = run(Some(seq + seq / 4));
    assert!(
        mid.stats.peak_live_bytes <= seq + seq / 4 + one,
        "{:?}",
        mid.stats
    );
    for r in [&tight, &roomy, &mid] {
        assert!(
            r.outputs == in_order.outputs,
            "a limit changed the ciphertexts"
        );
    }
    eprintln!(
        "in order {seq} bytes; parallel default peak {} (batch {}), at 1.25x {} (batch {})",
        roomy.stats.peak_live_bytes,
        roomy.stats.widest_batch,
        mid.stats.peak_live_bytes,
        mid.stats.widest_batch
    );
}

// ---- the split commands through the built binary ----

fn fails(o: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "stderr: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        stderr.contains(needle),
        "expected \"{needle}\" in: {stderr}"
    );
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fhec-e2e-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_plan(dir: &Path, name: &str, plan: &Plan) -> String {
    let p = dir.join(name);
    std::fs::write(&p, binary::to_bytes(plan).unwrap()).unwrap();
    p.display().to_string()
}

#[test]
fn split_commands_with_keys_on_separate_sides() {
    let root = scratch("split");
    let (client, server) = (root.join("client"), root.join("server"));
    std::fs::create_dir_all(&server).unwrap();
    let (graph, out) = compile_small("e2e-split-a");
    let (_, other) = compile_small("e2e-split-b");
    let plan = write_plan(&root, "a.fhecplan", &out.plan);
    let plan_b = write_plan(&root, "b.fhecplan", &other.plan);
    let s = |p: &Path| p.display().to_string();

    // Insecure parameters need the explicit opt-in.
    fails(
        &fhec(&["keygen", &plan, "--out", &s(&client)]),
        "--allow-insecure",
    );
    ok(&fhec(&[
        "keygen",
        &plan,
        "--out",
        &s(&client),
        "--allow-insecure",
    ]));
    // The server receives the evaluation keys only.
    std::fs::rename(client.join("eval.keys"), server.join("eval.keys")).unwrap();
    assert!(client.join("secret.key").exists() && client.join("public.key").exists());

    let frame = frames(&[1, 8], 1, 4242, 1.0).unwrap().remove(0);
    let npy = root.join("frame.npy");
    std::fs::write(&npy, to_npy_f32(&frame[0])).unwrap();
    let in_ct = s(&root.join("in.ct"));
    let out_ct = s(&server.join("out.ct"));
    let out_npy = s(&client.join("out.npy"));
    ok(&fhec(&[
        "encrypt",
        &plan,
        "--public-key",
        &s(&client.join("public.key")),
        "--input",
        &s(&npy),
        "-o",
        &in_ct,
        "--allow-insecure",
    ]));
    // The server command has no way to take a secret key.
    let o = fhec(&[
        "run",
        &plan,
        "--eval-keys",
        &s(&server.join("eval.keys")),
        "--secret-key",
        &s(&client.join("secret.key")),
        "--input",
        &in_ct,
        "-o",
        &out_ct,
        "--allow-insecure",
    ]);
    assert_eq!(o.status.code(), Some(2));
    ok(&fhec(&[
        "run",
        &plan,
        "--eval-keys",
        &s(&server.join("eval.keys")),
        "--input",
        &in_ct,
        "-o",
        &out_ct,
        "--allow-insecure",
    ]));
    ok(&fhec(&[
        "decrypt",
        &plan,
        "--secret-key",
        &s(&client.join("secret.key")),
        "--input",
        &out_ct,
        "-o",
        &out_npy,
        "--allow-insecure",
    ]));
    let got = read_npy(Path::new(&out_npy)).unwrap();
    let reference = interpret(&graph, &frame).unwrap();
    assert_eq!(got.shape, reference[0].shape);
    // float32 output file plus the approximation error bound of the in-process test.
    let err = max_abs(&got.data, &reference[0].data);
    assert!(err < 5e-3, "split commands vs reference: {err:e}");

    // Keys from another plan's keygen are refused, even with the same parameters.
    let other_dir = root.join("other");
    ok(&fhec(&[
        "keygen",
        &plan_b,
        "--out",
        &s(&other_dir),
        "--allow-insecure",
    ]));
    fails(
        &fhec(&[
            "run",
            &plan,
            "--eval-keys",
            &s(&other_dir.join("eval.keys")),
            "--input",
            &in_ct,
            "-o",
            &s(&root.join("never.ct")),
            "--allow-insecure",
        ]),
        "another plan",
    );
    assert!(!root.join("never.ct").exists());
    fails(
        &fhec(&[
            "decrypt",
            &plan,
            "--secret-key",
            &s(&other_dir.join("secret.key")),
            "--input",
            &out_ct,
            "-o",
            &s(&root.join("never.npy")),
            "--allow-insecure",
        ]),
        "another plan",
    );

    // A second keygen for the same plan makes another key set: its eval.keys are refused for inputs
    // encrypted under the first one's public key, and its secret key for the first one's outputs.
    let again = root.join("again");
    ok(&fhec(&[
        "keygen",
        &plan,
        "--out",
        &s(&again),
        "--allow-insecure",
    ]));
    fails(
        &fhec(&[
            "run",
            &plan,
            "--eval-keys",
            &s(&again.join("eval.keys")),
            "--input",
            &in_ct,
            "-o",
            &s(&root.join("never.ct")),
            "--allow-insecure",
        ]),
        "another keygen",
    );
    fails(
        &fhec(&[
            "decrypt",
            &plan,
            "--secret-key",
            &s(&again.join("secret.key")),
            "--input",
            &out_ct,
            "-o",
            &s(&root.join("never.npy")),
            "--allow-insecure",
        ]),
        "another keygen",
    );
    // Truncated or tampered evaluation keys are refused when the server opens them, before it runs.
    let keys = std::fs::read(server.join("eval.keys")).unwrap();
    let bad_keys = root.join("bad-eval.keys");
    let mut flipped = keys.clone();
    flipped[keys.len() / 2] ^= 0x04;
    for (content, needle) in [
        (flipped, "corrupt"),
        (keys[..keys.len() - 1].to_vec(), "corrupt or truncated"),
        (keys[..keys.len() / 2].to_vec(), "corrupt or truncated"),
    ] {
        std::fs::write(&bad_keys, content).unwrap();
        fails(
            &fhec(&[
                "run",
                &plan,
                "--eval-keys",
                &s(&bad_keys),
                "--input",
                &in_ct,
                "-o",
                &s(&root.join("never.ct")),
                "--allow-insecure",
            ]),
            needle,
        );
    }
    assert!(!root.join("never.ct").exists());

    // Tampered and truncated ciphertext files are errors, and nothing is written.
    let bytes = std::fs::read(&out_ct).unwrap();
    let mut tampered = bytes.clone();
    let mid = tampered.len() / 2;
    tampered[mid] ^= 0x01;
    let bad = s(&root.join("bad.ct"));
    for (content, needle) in [
        (tampered, "corrupt"),
        (bytes[..bytes.len() / 3].to_vec(), "corrupt"),
        (bytes[..10].to_vec(), "truncated"),
    ] {
        std::fs::write(&bad, content).unwrap();
        fails(
            &fhec(&[
                "decrypt",
                &plan,
                "--secret-key",
                &s(&client.join("secret.key")),
                "--input",
                &bad,
                "-o",
                &s(&root.join("never.npy")),
                "--allow-insecure",
            ]),
            needle,
        );
    }
    assert!(!root.join("never.npy").exists());
    // Inputs are not outputs.
    fails(
        &fhec(&[
            "decrypt",
            &plan,
            "--secret-key",
            &s(&client.join("secret.key")),
            "--input",
            &in_ct,
            "-o",
            &s(&root.join("never.npy")),
            "--allow-insecure",
        ]),
        "expected encrypted outputs",
    );
    let _ = std::fs::remove_dir_all(&root);
}

// ---- `fhec infer PLAN --json` on an ONNX model ----

/// A minimal protobuf writer for the few ONNX messages a two-layer model needs (field numbers from
/// onnx.proto), so that the test does not depend on an exporter.
mod onnx_writer {
    fn varint(buf: &mut Vec<u8>, mut v: u64) {
        while v >= 0x80 {
            buf.push((v as u8) | 0x80);
            v >>= 7;
        }
        buf.push(v as u8);
    }
    fn int(buf: &mut Vec<u8>, field: u64, v: i64) {
        varint(buf, field << 3);
        varint(buf, v as u64);
    }
    fn bytes(buf: &mut Vec<u8>, field: u64, data: &[u8]) {
        varint(buf, (field << 3) | 2);
        varint(buf, data.len() as u64);
        buf.extend_from_slice(data);
    }
    fn tensor(name: &str, dims: &[i64], data: &[f32]) -> Vec<u8> {
        let mut t = Vec::new();
        for &d in dims {
            int(&mut t, 1, d);
        }
        int(&mut t, 2, 1); // FLOAT
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes(&mut t, 4, &raw); // packed float_data
        bytes(&mut t, 8, name.as_bytes());
        t
    }
    fn value_info(name: &str, dims: &[i64]) -> Vec<u8> {
        let mut shape = Vec::new();
        for &d in dims {
            let mut dim = Vec::new();
            int(&mut dim, 1, d);
            bytes(&mut shape, 1, &dim);
        }
        let mut tensor_type = Vec::new();
        int(&mut tensor_type, 1, 1);
        bytes(&mut tensor_type, 2, &shape);
        let mut ty = Vec::new();
        bytes(&mut ty, 1, &tensor_type);
        let mut v = Vec::new();
        bytes(&mut v, 1, name.as_bytes());
        bytes(&mut v, 2, &ty);
        v
    }
    fn node(op: &str, inputs: &[&str], output: &str, trans_b: bool) -> Vec<u8> {
        let mut n = Vec::new();
        for i in inputs {
            bytes(&mut n, 1, i.as_bytes());
        }
        bytes(&mut n, 2, output.as_bytes());
        bytes(&mut n, 3, output.as_bytes());
        bytes(&mut n, 4, op.as_bytes());
        if trans_b {
            let mut a = Vec::new();
            bytes(&mut a, 1, b"transB");
            int(&mut a, 3, 1);
            int(&mut a, 20, 2); // INT
            bytes(&mut n, 5, &a);
        }
        n
    }

    /// x[1,8] -> Gemm(16) -> Tanh -> Gemm(4) with the given weights ([out, in], transB = 1).
    pub fn tanh_mlp(w1: &[f32], b1: &[f32], w2: &[f32], b2: &[f32]) -> Vec<u8> {
        let mut g = Vec::new();
        bytes(&mut g, 1, &node("Gemm", &["x", "w1", "b1"], "fc1", true));
        bytes(&mut g, 1, &node("Tanh", &["fc1"], "tanh1", false));
        bytes(&mut g, 1, &node("Gemm", &["tanh1", "w2", "b2"], "y", true));
        bytes(&mut g, 2, b"tanh_mlp");
        bytes(&mut g, 5, &tensor("w1", &[16, 8], w1));
        bytes(&mut g, 5, &tensor("b1", &[16], b1));
        bytes(&mut g, 5, &tensor("w2", &[4, 16], w2));
        bytes(&mut g, 5, &tensor("b2", &[4], b2));
        bytes(&mut g, 11, &value_info("x", &[1, 8]));
        bytes(&mut g, 12, &value_info("y", &[1, 4]));
        let mut opset = Vec::new();
        bytes(&mut opset, 1, b"");
        int(&mut opset, 2, 17);
        let mut m = Vec::new();
        int(&mut m, 1, 8);
        bytes(&mut m, 8, &opset);
        bytes(&mut m, 7, &g);
        m
    }
}

#[test]
fn infer_plan_json_report() {
    use fhec_compiler::testutil::pseudo_random;
    let root = scratch("infer");
    let f32s = |seed: u64, n: usize, k: f64| -> Vec<f32> {
        pseudo_random(seed, n)
            .into_iter()
            .map(|v| (v * k) as f32)
            .collect()
    };
    let model = root.join("tanh_mlp.onnx");
    let onnx = onnx_writer::tanh_mlp(
        &f32s(1, 128, 0.5),
        &f32s(2, 16, 0.1),
        &f32s(3, 64, 0.4),
        &f32s(4, 4, 0.1),
    );
    std::fs::write(&model, onnx).unwrap();
    let graph = fhec_onnx::import_file(&model).unwrap();
    let mut opts = options(PRESET, 10).unwrap();
    opts.fingerprint = "e2e-infer".into();
    opts.source_model = Some(model.display().to_string());
    let cal = frames(&[1, 8], 32, 11, 1.0).unwrap();
    let out = compile(graph.clone(), opts, cal, None, false).unwrap();
    let plan = write_plan(&root, "mlp.fhecplan", &out.plan);
    let test = frames(&[1, 8], 4, 77, 1.0).unwrap();
    let batch: Vec<f64> = test.iter().flat_map(|f| f[0].data.clone()).collect();
    let npy = root.join("frames.npy");
    std::fs::write(
        &npy,
        to_npy_f32(&fhec_ir::Tensor::new(vec![4, 8], batch).unwrap()),
    )
    .unwrap();
    let npy = npy.display().to_string();

    fails(
        &fhec(&["infer", &plan, "--input", &npy, "--json"]),
        "--allow-insecure",
    );
    let text = ok(&fhec(&[
        "infer",
        &plan,
        "--input",
        &npy,
        "--json",
        "--allow-insecure",
    ]));
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in [
        "outputs",
        "reference",
        "max_abs_error",
        "r2",
        "seconds",
        "peak_rss_bytes",
        "blocks",
        "params",
    ] {
        assert!(r.get(key).is_some(), "missing {key} in {text}");
    }
    let rows = |k: &str| -> Vec<Vec<f64>> { serde_json::from_value(r[k].clone()).unwrap() };
    let (outputs, reference) = (rows("outputs"), rows("reference"));
    assert_eq!(outputs.len(), 4);
    // The report's reference is the interpreter's output on the same (float32-rounded) frames.
    for (f, want) in test.iter().zip(&reference) {
        let x: Vec<f64> = f[0].data.iter().map(|&v| f64::from(v as f32)).collect();
        let t = fhec_ir::Tensor::new(vec![1, 8], x).unwrap();
        let got = interpret(&graph, &[t]).unwrap();
        assert!(max_abs(&got[0].data, want) < 1e-12);
    }
    let worst = outputs
        .iter()
        .zip(&reference)
        .map(|(o, w)| max_abs(o, w))
        .fold(0.0, f64::max);
    let reported = r["max_abs_error"].as_f64().unwrap();
    assert!((worst - reported).abs() < 1e-12, "{worst} vs {reported}");
    // The approximation bound of the in-process test.
    assert!(reported < 5e-3, "max abs error {reported}");
    assert!(r["r2"].as_f64().unwrap() > 0.999, "{}", r["r2"]);
    assert!(r["peak_rss_bytes"].as_u64().unwrap() > 0);
    // The executor's counters are part of the JSON contract (added in sessions 8, 9 and 10).
    for key in [
        "fused_sums",
        "fused_products",
        "fused_fallbacks",
        "in_place_ops",
        "fused_mul_rescales",
        "paired_bootstraps",
    ] {
        assert!(r["run"][key].is_u64(), "run.{key} missing in {text}");
    }
    let params = &r["params"];
    assert_eq!(params["log_n"], 12);
    assert!(
        params["security_bits"].is_null(),
        "test parameters are not secure"
    );
    assert_eq!(params["bootstraps"], 0);
    assert!(params["log_qp"].as_f64().unwrap() > 400.0);
    let blocks = r["blocks"].as_array().unwrap();
    assert!(!blocks.is_empty(), "no blocks in {text}");
    for b in blocks {
        assert!(b["name"].is_string() && b["seconds"].as_f64().unwrap() >= 0.0);
        // Per-block MAE of decrypted vs plaintext intermediate values, same approximation bound.
        assert!(b["mae"].as_f64().unwrap() < 5e-3, "{b}");
    }
    let _ = std::fs::remove_dir_all(&root);
}
