//! A synthetic plan with independent ciphertexts, for the executor's tests and its sequential vs
//! parallel benchmark (bench/navigation/exec_bench): the shape of a multi-ciphertext tensor going through
//! a linear layer and a per-ciphertext activation, at any parameters.

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::{
    ConstData, Constant, CtId, CtOp, Instr, PackedCt, Plan, PtId, SlotRun, TensorSignature,
    PLAN_FORMAT_VERSION,
};

/// Elements per ciphertext (each ciphertext holds them replicated with this period).
pub const CHAIN_WIDTH: usize = 8;

/// Rotation steps of each chain's linear layer (one hoist group per chain).
const STEPS: [i64; 3] = [1, 2, 3];

/// A plan over one input tensor of `cts * CHAIN_WIDTH` values held in `cts` ciphertexts. Each
/// ciphertext runs its own chain, emitted after the previous chain in plan order:
/// y = w_0 x + sum_k w_k rot(x, k) (hoisted rotations, plaintext products, one rescale), then `depth`
/// times y = y^2 + 1/8 (relinearisation and a rescale each). It uses 1 + `depth` levels; the output
/// tensor holds the `cts` results. Nothing connects the chains, so they can all run at once.
pub fn independent_chains(
    params: CkksParamsLiteral,
    cts: usize,
    depth: usize,
    fingerprint: &str,
) -> Plan {
    let slots = 1usize << params.log_slots;
    let top = params.max_level() as u32;
    let s = f64::from(params.log_default_scale);
    let log_q = params.log_q.clone();
    let q = |l: u32| f64::from(log_q.get(l as usize).copied().unwrap_or(0));
    let mut instrs = Vec::new();
    let mut next_value = 0u32;
    let mut fresh = || {
        next_value += 1;
        CtId(next_value - 1)
    };
    let mut push = |out: CtId, op: CtOp, level: u32, log_scale: f64, free: &[CtId]| {
        instrs.push(Instr {
            out,
            op,
            level,
            log_scale,
            node: Some(0),
            free_after: free.to_vec(),
        });
    };
    let constant_of = |chain: usize, k: usize| PtId((chain * (STEPS.len() + 1) + k) as u32);
    let packed = |value: CtId, chain: usize, level: u32, log_scale: f64| PackedCt {
        value,
        level,
        log_scale,
        period: CHAIN_WIDTH,
        runs: vec![SlotRun {
            slot_start: 0,
            slot_step: 1,
            element_start: chain * CHAIN_WIDTH,
            element_step: 1,
            count: CHAIN_WIDTH,
        }],
    };
    let mut inputs = Vec::with_capacity(cts);
    let mut outputs = Vec::with_capacity(cts);
    let mut constants = Vec::new();
    for chain in 0..cts {
        let x = fresh();
        push(
            x,
            CtOp::Input {
                input: 0,
                ct: chain as u32,
            },
            top,
            s,
            &[],
        );
        inputs.push(packed(x, chain, top, s));
        let rotated: Vec<CtId> = STEPS
            .iter()
            .map(|&steps| {
                let r = fresh();
                push(
                    r,
                    CtOp::Rotate {
                        x,
                        steps,
                        hoist: Some(chain as u32),
                    },
                    top,
                    s,
                    &[],
                );
                r
            })
            .collect();
        for k in 0..=STEPS.len() {
            // Weights in [-0.3, 0.3], so |y| <= 1.2 max |x|.
            constants.push(Constant {
                label: format!("w{chain}_{k}"),
                data: ConstData::Real(
                    (0..CHAIN_WIDTH)
                        .map(|i| 0.3 * (((chain + 3 * k + 5 * i) % 7) as f64 / 3.0 - 1.0))
                        .collect(),
                ),
            });
        }
        let mut sum = fresh();
        push(
            sum,
            CtOp::MulPlain {
                x,
                c: constant_of(chain, 0),
                pt_log_scale: s,
            },
            top,
            2.0 * s,
            &[x],
        );
        for (k, &r) in rotated.iter().enumerate() {
            let p = fresh();
            push(
                p,
                CtOp::MulPlain {
                    x: r,
                    c: constant_of(chain, k + 1),
                    pt_log_scale: s,
                },
                top,
                2.0 * s,
                &[r],
            );
            let added = fresh();
            push(added, CtOp::Add { a: sum, b: p }, top, 2.0 * s, &[sum, p]);
            sum = added;
        }
        let mut y = fresh();
        let mut level = top - 1;
        let mut log_scale = 2.0 * s - q(top);
        push(y, CtOp::Rescale { x: sum }, level, log_scale, &[sum]);
        for _ in 0..depth {
            let sq = fresh();
            push(sq, CtOp::MulCt { a: y, b: y }, level, 2.0 * log_scale, &[y]);
            let relin = fresh();
            push(
                relin,
                CtOp::Relinearize { x: sq },
                level,
                2.0 * log_scale,
                &[sq],
            );
            let rescaled = fresh();
            log_scale = 2.0 * log_scale - q(level);
            level -= 1;
            push(
                rescaled,
                CtOp::Rescale { x: relin },
                level,
                log_scale,
                &[relin],
            );
            y = fresh();
            push(
                y,
                CtOp::AddConst {
                    x: rescaled,
                    value: 0.125,
                },
                level,
                log_scale,
                &[rescaled],
            );
        }
        outputs.push(packed(y, chain, level, log_scale));
    }
    let len = cts * CHAIN_WIDTH;
    Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "independent chains".into(),
        model_fingerprint: fingerprint.into(),
        source_model: None,
        params,
        bootstrap: None,
        slots,
        inputs: vec![TensorSignature {
            name: "x".into(),
            shape: vec![1, len],
            cts: inputs,
        }],
        outputs: vec![TensorSignature {
            name: "y".into(),
            shape: vec![1, len],
            cts: outputs,
        }],
        constants,
        instrs,
        rotations: STEPS.to_vec(),
        needs_conjugation: false,
        blocks: Vec::new(),
        domains: Vec::new(),
        nodes: vec!["chains".into()],
    }
}
