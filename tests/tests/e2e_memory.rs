//! The server's memory settings do not change what it computes: the scratch pool's bound
//! (`ExecOptions::scratch_pool_bytes`, `ring::scratch::set_max_kept_bytes`) frees the buffers beyond
//! it and the ciphertexts stay the same bit for bit. One test in its own process: the pool and its
//! bound are process-wide. TEST_INSECURE_N12_L8 (small and fast); release mode only, as the other
//! encrypted end-to-end tests.
#![cfg(not(debug_assertions))]
#![allow(clippy::unwrap_used, clippy::panic, reason = "tests fail by panicking")]

use fhec_compiler::compile;
use fhec_compiler::testutil::{dense, frames, options};
use fhec_ir::ckks_params::AllowInsecure;
use fhec_ir::{Graph, Op};
use fhec_runtime::ckks::Parameters;
use fhec_runtime::exec::{encrypt_inputs, generate_keys, ExecOptions, PlanExecutor, Schedule};
use fhec_runtime::ring::scratch;

/// x[1,8] -> dense 16 -> tanh -> dense 4 (rotations, products, rescales: every kind of temporary).
fn small_graph() -> Graph {
    let mut g = Graph::new();
    let x = g.add_input("x", vec![1, 8]);
    let h = dense(&mut g, "fc1", x, 8, 16, 1).unwrap();
    let t = g.add_node("tanh1", Op::Tanh, &[h]).unwrap();
    let y = dense(&mut g, "fc2", t, 16, 4, 3).unwrap();
    g.add_output("y", y).unwrap();
    g
}

#[test]
fn the_scratch_pool_bound_frees_buffers_beyond_it_and_changes_no_ciphertext() {
    const MIB: usize = 1 << 20;
    // The bound frees what is kept beyond it at once, and buffers given back beyond it are freed.
    let default = scratch::set_max_kept_bytes(None);
    for _ in 0..4 {
        scratch::give(vec![0u64; MIB / 8]);
    }
    assert!(
        scratch::kept_bytes() >= 4 * MIB,
        "{}",
        scratch::kept_bytes()
    );
    assert_eq!(scratch::set_max_kept_bytes(Some(2 * MIB)), default);
    assert!(
        scratch::kept_bytes() <= 2 * MIB,
        "{}",
        scratch::kept_bytes()
    );
    assert_eq!(scratch::set_max_kept_bytes(Some(0)), 2 * MIB);
    assert_eq!(scratch::kept_bytes(), 0);
    scratch::give(vec![0u64; MIB / 8]);
    assert_eq!(
        scratch::kept_bytes(),
        0,
        "a buffer beyond the bound is freed"
    );
    // A buffer taken under the bound is still of the asked length (the pool serves or allocates).
    assert_eq!(scratch::take(1000).len(), 1000);
    scratch::set_max_kept_bytes(None);

    let mut opts = options("TEST_INSECURE_N12_L8", 10).unwrap();
    opts.fingerprint = "e2e-memory".into();
    let cal = frames(&[1, 8], 16, 11, 1.0).unwrap();
    let plan = compile(small_graph(), opts, cal, None, false).unwrap().plan;
    let params = Parameters::new(&plan.params, AllowInsecure::YesForTestsOnly).unwrap();
    let keys = generate_keys(&plan, &params, None).unwrap();
    let executor = PlanExecutor::new(&plan, &params, keys.eval).unwrap();
    let x = frames(&[1, 8], 1, 5, 1.0).unwrap()[0][0].data.clone();
    let cts = encrypt_inputs(&plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let free = executor.run(cts.clone(), &ExecOptions::default()).unwrap();
    for schedule in [Schedule::Sequential, Schedule::Parallel { width: 2 }] {
        for bound in [0u64, 64 << 10] {
            let bounded = executor
                .run(
                    cts.clone(),
                    &ExecOptions {
                        schedule,
                        scratch_pool_bytes: Some(bound),
                        ..ExecOptions::default()
                    },
                )
                .unwrap();
            assert!(
                bounded.outputs == free.outputs,
                "{schedule:?}, bound {bound}: the ciphertexts differ"
            );
            // The run restores the bound it found (the default here).
            assert_eq!(scratch::set_max_kept_bytes(None), default);
            // Its time split adds up to its wall time (the remainder is `other`, never negative).
            let o = &bounded.stats.op_seconds;
            assert!(o.rotations > 0.0 && o.ct_pt_mults > 0.0, "{o:?}");
            assert!(
                (o.total() - bounded.stats.seconds).abs() <= 1e-6 * bounded.stats.seconds.max(1.0),
                "{o:?} vs {}",
                bounded.stats.seconds
            );
        }
    }
}
