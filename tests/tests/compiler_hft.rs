//! The frequency-domain (HFT) convolution lowering against independent f64 references: the emitted
//! plan run by the slot simulator vs direct convolution (`conv_direct`), and the 2-D DFT levels vs a
//! direct O(n^2) 2-D DFT. The cost model's HFT figure is checked against the emitted instructions.
//!
//! Tolerance: no approximation is involved, the plan is exact linear algebra in f64. A DFT of n
//! points sums n products of unit twiddles, so rounding grows like log2(n) * 2^-52 per value for the
//! factorised transform; the grids here have at most 2^11 points and values below 10, which puts the
//! error near 1e-13. 1e-9 relative to the largest reference value leaves room and still catches a wrong
//! twiddle, tap or mask (errors of order 1).

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use fhec_compiler::cost::{lowering_cost, CostTable};
use fhec_compiler::lower::builder::CircuitBuilder;
use fhec_compiler::lower::conv::{conv_direct, ConvGeometry};
use fhec_compiler::lower::hft::{emit_forward_dft, lower_conv_hft, GridGeometry};
use fhec_compiler::lower::layout::{ChannelPlace, GridLayout};
use fhec_compiler::passes::select_conv::{dense_chw_input, hft_cost, scratch_plan};
use fhec_compiler::testutil::pseudo_random;
use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::{simulate, ConstData, CtOp, PackedCt, SlotRun, TensorSignature, C64};
use fhec_ir::Tensor;

const REL_TOL: f64 = 1e-9;

fn params(log_slots: u32) -> CkksParamsLiteral {
    let mut p = CkksParamsLiteral::preset("TEST_INSECURE_N12_L8").unwrap();
    p.log_n = log_slots + 1;
    p.log_slots = log_slots;
    p
}

/// A signature reading every slot of `cts` not used by `layout` (to check they are zero).
fn rest_signature(layout: &GridLayout, slots: usize) -> (TensorSignature, usize) {
    let mut used = vec![vec![false; slots]; layout.cts.len()];
    for c in 0..layout.channels {
        for y in 0..layout.height {
            for x in 0..layout.width {
                let (ct, s) = layout.slot(c, y, x);
                used[ct][s] = true;
            }
        }
    }
    let mut n = 0;
    let cts = layout
        .cts
        .iter()
        .zip(&used)
        .map(|(&value, u)| {
            let runs = (0..slots)
                .filter(|s| !u[*s])
                .map(|s| {
                    n += 1;
                    SlotRun {
                        slot_start: s,
                        slot_step: 1,
                        element_start: n - 1,
                        element_step: 1,
                        count: 1,
                    }
                })
                .collect();
            PackedCt {
                value,
                level: 0,
                log_scale: 0.0,
                period: slots,
                runs,
            }
        })
        .collect();
    (
        TensorSignature {
            name: "rest".into(),
            shape: vec![n],
            cts,
        },
        n,
    )
}

/// Input layouts the lowering must accept.
#[derive(Clone, Copy, Debug)]
enum Input {
    /// Dense CHW (the encryptor's and the packed lowering's layout): gathered.
    Dense,
    /// Already a grid with pitch `row_step`, one channel per block (the mask folds).
    Grid { row_step: usize },
    /// Columns 2 apart, rows at an odd step: not a grid the lowering can adopt, gathered per element.
    Gapped,
    /// A strided lowering's multiplexed output: rows 2*pitch apart, columns 2 apart, four channels
    /// per block in the lanes (0, 1, pitch, pitch + 1) the stride leaves free; gathered by one masked
    /// rotation per channel onto the same lattice.
    Lanes { pitch: usize },
}

/// Emits the conv on a fresh plan whose input has `kind` layout, with garbage on every slot the
/// layout does not name (the lowering must mask it), simulates it and compares with direct
/// convolution; checks every other output slot is zero. Returns the output layout.
fn check_conv(g: &ConvGeometry, log_slots: u32, kind: Input, seed: u64) -> GridLayout {
    let slots = 1usize << log_slots;
    let mut b = CircuitBuilder::new(scratch_plan(&params(log_slots)));
    let input = match kind {
        Input::Dense => dense_chw_input(&mut b, g.in_c, g.in_h, g.in_w).unwrap(),
        Input::Grid { row_step } => {
            let ly = (g.in_h + g.pads[0] + g.pads[2]).next_power_of_two();
            let block = ly * row_step;
            let per = slots / block;
            let n_ct = g.in_c.div_ceil(per);
            let cts = (0..n_ct)
                .map(|k| {
                    b.emit(CtOp::Input {
                        input: 0,
                        ct: k as u32,
                    })
                })
                .collect();
            GridLayout {
                cts,
                channels: g.in_c,
                height: g.in_h,
                width: g.in_w,
                row_step,
                col_step: 1,
                places: (0..g.in_c)
                    .map(|c| ChannelPlace {
                        ct: c / per,
                        base: (c % per) * block + g.pads[0] * row_step + g.pads[1],
                    })
                    .collect(),
                replica_period: slots,
            }
        }
        Input::Lanes { pitch } => {
            let row_step = 2 * pitch;
            let ly = (g.in_h + g.pads[0] + g.pads[2]).next_power_of_two();
            let block = ly * row_step;
            let lanes = [0, 1, pitch, pitch + 1];
            let n_ct = g.in_c.div_ceil(4 * (slots / block));
            let cts = (0..n_ct)
                .map(|k| {
                    b.emit(CtOp::Input {
                        input: 0,
                        ct: k as u32,
                    })
                })
                .collect();
            GridLayout {
                cts,
                channels: g.in_c,
                height: g.in_h,
                width: g.in_w,
                row_step,
                col_step: 2,
                places: (0..g.in_c)
                    .map(|c| {
                        let blk = c / 4;
                        ChannelPlace {
                            ct: blk / (slots / block),
                            base: (blk % (slots / block)) * block + lanes[c % 4],
                        }
                    })
                    .collect(),
                replica_period: slots,
            }
        }
        Input::Gapped => {
            let row_step = 2 * g.in_w + 1;
            let ct = b.emit(CtOp::Input { input: 0, ct: 0 });
            GridLayout {
                cts: vec![ct],
                channels: g.in_c,
                height: g.in_h,
                width: g.in_w,
                row_step,
                col_step: 2,
                places: (0..g.in_c)
                    .map(|c| ChannelPlace {
                        ct: 0,
                        base: c * g.in_h * row_step,
                    })
                    .collect(),
                replica_period: slots,
            }
        }
    };
    input.validate(slots).unwrap();
    b.plan.inputs = vec![input.signature("x", &[g.in_c, g.in_h, g.in_w])];
    // Garbage on the slots the input layout leaves free.
    let (rest_in, _) = rest_signature(&input, slots);
    let mut noisy = input.clone();
    for (k, ct) in input.cts.iter().enumerate() {
        let mut v = vec![0.0; slots];
        let junk = pseudo_random(seed + 1000 + k as u64, slots);
        for r in &rest_in.cts[k].runs {
            v[r.slot_start] = 3.0 + junk[r.slot_start];
        }
        let c = b.constant(format!("junk{k}"), ConstData::Real(v));
        noisy.cts[k] = b.add_plain(*ct, c);
    }
    let weight = Tensor::new(
        vec![g.out_c, g.in_c, g.k_h, g.k_w],
        pseudo_random(seed, g.out_c * g.in_c * g.k_h * g.k_w),
    )
    .unwrap();
    let bias = pseudo_random(seed + 1, g.out_c);
    let out = lower_conv_hft(&mut b, &noisy, g, &weight, &bias, "conv").unwrap();
    out.validate(slots).unwrap();
    let (rest, n_rest) = rest_signature(&out, slots);
    b.plan.outputs = vec![out.signature("y", &[g.out_c, g.out_h(), g.out_w()]), rest];
    let plan = b.finish();
    let x = pseudo_random(seed + 2, g.in_c * g.in_h * g.in_w);
    let want = conv_direct(g, &weight, &bias, &x);
    let sim = simulate(&plan, &[x]).unwrap();
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (i, (a, w)) in sim.outputs[0].iter().zip(&want).enumerate() {
        assert!(
            (a - w).abs() <= REL_TOL * scale,
            "{g:?} {kind:?}: output {i}: {a} vs {w}"
        );
    }
    assert_eq!(sim.outputs[1].len(), n_rest);
    let worst = sim.outputs[1].iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(
        worst <= REL_TOL * scale,
        "{g:?} {kind:?}: a slot outside the output holds {worst}"
    );
    // Output layout: gapped by the stride, one block per channel.
    assert_eq!(out.col_step % g.stride[1], 0);
    assert_eq!(out.row_step % g.stride[0], 0);
    out
}

fn geom(
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    k: usize,
    s: usize,
    pads: [usize; 4],
) -> ConvGeometry {
    ConvGeometry {
        in_c: c,
        in_h: h,
        in_w: w,
        out_c: o,
        k_h: k,
        k_w: k,
        stride: [s, s],
        pads,
        dilation: [1, 1],
    }
}

#[test]
fn hft_conv_matches_direct_convolution() {
    // (C, H, W, O, k, stride, pads [t, l, b, r], log_slots)
    let cases = [
        (1, 6, 6, 1, 3, 1, [0; 4], 10),
        (1, 6, 6, 2, 3, 1, [0; 4], 10),
        (2, 7, 5, 3, 3, 2, [1; 4], 10),
        (3, 8, 8, 2, 2, 2, [0; 4], 11),
        (1, 9, 9, 1, 4, 3, [1, 2, 0, 1], 11),
        (2, 6, 10, 4, 1, 1, [0; 4], 12),
        (1, 10, 15, 2, 8, 2, [0; 4], 12),
        (3, 5, 5, 4, 3, 1, [1; 4], 12),
        (3, 12, 7, 4, 5, 3, [2; 4], 12),
    ];
    for (k, &(c, h, w, o, kk, s, pads, ls)) in cases.iter().enumerate() {
        let g = geom(c, h, w, o, kk, s, pads);
        check_conv(&g, ls, Input::Dense, 10 + k as u64);
        let pitch = (w + pads[1] + pads[3]).next_power_of_two();
        check_conv(&g, ls, Input::Grid { row_step: pitch }, 20 + k as u64);
        check_conv(
            &g,
            ls,
            Input::Grid {
                row_step: 2 * pitch,
            },
            30 + k as u64,
        );
        check_conv(&g, ls, Input::Gapped, 40 + k as u64);
        // Lanes hold rows of 2 * W slots: the source grid's pitch is at least that.
        let lane_pitch = (2 * (w + pads[1] + pads[3])).next_power_of_two();
        check_conv(&g, ls, Input::Lanes { pitch: lane_pitch }, 50 + k as u64);
    }
}

#[test]
fn hft_conv_with_rectangular_kernel_and_dilation() {
    let mut g = geom(2, 9, 11, 3, 3, 1, [0, 1, 2, 1]);
    g.k_w = 2;
    g.stride = [2, 1];
    g.dilation = [2, 1];
    check_conv(&g, 11, Input::Dense, 5);
}

#[test]
fn hft_convs_chain_on_the_gapped_output_without_a_gather() {
    // conv A (stride 2) leaves a gapped grid; conv B reads it in place: its mask folds into the first
    // DFT level, so B adds no gather level (depth = 2 * levels + 1).
    let slots_log = 12;
    let slots = 1usize << slots_log;
    let ga = geom(2, 12, 12, 3, 3, 2, [1; 4]);
    let gb = geom(3, ga.out_h(), ga.out_w(), 2, 3, 1, [0; 4]);
    let mut b = CircuitBuilder::new(scratch_plan(&params(slots_log)));
    let input = dense_chw_input(&mut b, 2, 12, 12).unwrap();
    b.plan.inputs = vec![input.signature("x", &[2, 12, 12])];
    let wa = Tensor::new(vec![3, 2, 3, 3], pseudo_random(1, 54)).unwrap();
    let wb = Tensor::new(vec![2, 3, 3, 3], pseudo_random(2, 54)).unwrap();
    let (ba, bb) = (pseudo_random(3, 3), pseudo_random(4, 2));
    let mid = lower_conv_hft(&mut b, &input, &ga, &wa, &ba, "a").unwrap();
    let before = b.plan.instrs.len();
    let out = lower_conv_hft(&mut b, &mid, &gb, &wb, &bb, "b").unwrap();
    let depth_b = lowering_cost(
        &b.plan.instrs[before..],
        &[],
        &CostTable::new(&params(slots_log)),
        8,
    )
    .depth;
    let grid_b = GridGeometry {
        slots,
        lx: 8,
        ly: 8,
        col_step: 2,
        row_step: 32,
    };
    let levels = grid_b
        .stages()
        .div_ceil(fhec_compiler::lower::hft::STAGES_PER_LEVEL) as u32;
    assert_eq!(
        depth_b,
        2 * levels + 1,
        "conv b gathered instead of folding"
    );
    b.plan.outputs = vec![out.signature("y", &[2, gb.out_h(), gb.out_w()])];
    let plan = b.finish();
    let x = pseudo_random(9, 2 * 144);
    let want = conv_direct(&gb, &wb, &bb, &conv_direct(&ga, &wa, &ba, &x));
    let got = simulate(&plan, &[x]).unwrap().outputs.remove(0);
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (a, w) in got.iter().zip(&want) {
        assert!((a - w).abs() <= REL_TOL * scale, "{a} vs {w}");
    }
}

/// Direct 2-D DFT of an ly x lx grid (row-major), O(n^2).
fn direct_dft(x: &[f64], ly: usize, lx: usize) -> Vec<C64> {
    let mut out = vec![C64::ZERO; ly * lx];
    for u in 0..ly {
        for v in 0..lx {
            let mut acc = C64::ZERO;
            for y in 0..ly {
                for xx in 0..lx {
                    let ph = -2.0
                        * std::f64::consts::PI
                        * ((u * y) as f64 / ly as f64 + (v * xx) as f64 / lx as f64);
                    acc = acc + C64::cis(ph).scale(x[y * lx + xx]);
                }
            }
            out[u * lx + v] = acc;
        }
    }
    out
}

fn bitrev(i: usize, n: usize) -> usize {
    let bits = n.trailing_zeros();
    if bits == 0 {
        0
    } else {
        i.reverse_bits() >> (usize::BITS - bits)
    }
}

#[test]
fn dft_levels_match_direct_dft() {
    // Grids of several shapes and lattice steps, two grids per ciphertext (blocks transform apart).
    for (lx, ly, col_step, row_step, log_slots) in [
        (8, 4, 1, 8, 6),
        (16, 8, 1, 32, 10),
        (4, 16, 2, 8, 8),
        (32, 2, 1, 32, 7),
        (1, 8, 1, 4, 6),
    ] {
        let slots = 1usize << log_slots;
        let grid = GridGeometry {
            slots,
            lx,
            ly,
            col_step,
            row_step,
        };
        let per = grid.per_ct();
        assert!(per >= 2);
        let mut b = CircuitBuilder::new(scratch_plan(&params(log_slots)));
        let x = b.emit(CtOp::Input { input: 0, ct: 0 });
        let n = lx * ly;
        let grids: Vec<Vec<f64>> = (0..2).map(|k| pseudo_random(50 + k, n)).collect();
        let runs: Vec<SlotRun> = (0..2)
            .flat_map(|k| (0..n).map(move |e| (k, e)))
            .map(|(k, e)| SlotRun {
                slot_start: k * grid.block() + grid.pos(e / lx, e % lx),
                slot_step: 1,
                element_start: k * n + e,
                element_step: 1,
                count: 1,
            })
            .collect();
        let sig = |name: &str, value| TensorSignature {
            name: name.into(),
            shape: vec![2 * n],
            cts: vec![PackedCt {
                value,
                level: 0,
                log_scale: 0.0,
                period: slots,
                runs: runs.clone(),
            }],
        };
        b.plan.inputs = vec![sig("x", x)];
        let z = emit_forward_dft(&mut b, x, &grid, "t").unwrap();
        // Real part (z + conj z)/2 and imaginary part (z - conj z)/(2i) as two outputs.
        let zc = b.emit(CtOp::Conjugate { x: z });
        let re2 = b.add(z, zc);
        let re = b.mul_const(re2, 0.5);
        let im2 = b.sub(z, zc);
        let k = b.constant(
            "minus_i_half".into(),
            ConstData::Complex {
                re: vec![0.0],
                im: vec![-0.5],
            },
        );
        let im = b.mul_plain(im2, k);
        b.plan.outputs = vec![sig("re", re), sig("im", im)];
        let plan = b.finish();
        let flat: Vec<f64> = grids.concat();
        let sim = simulate(&plan, &[flat]).unwrap();
        for (k, gk) in grids.iter().enumerate() {
            let want = direct_dft(gk, ly, lx);
            for y in 0..ly {
                for xx in 0..lx {
                    // Decimation in frequency: slot (y, x) holds frequency (bitrev y, bitrev x).
                    let w = want[bitrev(y, ly) * lx + bitrev(xx, lx)];
                    let e = k * n + y * lx + xx;
                    let (gr, gi) = (sim.outputs[0][e], sim.outputs[1][e]);
                    let tol = REL_TOL * n as f64;
                    assert!(
                        (gr - w.re).abs() < tol && (gi - w.im).abs() < tol,
                        "{lx}x{ly}: grid {k} at ({y}, {xx}): {gr}+{gi}i vs {}+{}i",
                        w.re,
                        w.im
                    );
                }
            }
        }
    }
}

#[test]
fn hft_layer_that_does_not_fit_names_the_layer() {
    // 1 x 40 x 40 with a 5x5 kernel: a 64 x 64 grid needs 4096 slots, the ciphertext has 1024.
    let g = geom(1, 40, 40, 1, 5, 1, [2; 4]);
    let mut b = CircuitBuilder::new(scratch_plan(&params(10)));
    let input = dense_chw_input(&mut b, 1, 30, 30).unwrap();
    let w = Tensor::new(vec![1, 1, 5, 5], pseudo_random(1, 25)).unwrap();
    // Shape mismatch first: the error names the layer and both shapes.
    let e = lower_conv_hft(&mut b, &input, &g, &w, &[], "conv_big").unwrap_err();
    assert!(e.to_string().contains("conv_big"), "{e}");
    let mut b10 = CircuitBuilder::new(scratch_plan(&params(10)));
    let cts: Vec<_> = (0..2)
        .map(|k| b10.emit(CtOp::Input { input: 0, ct: k }))
        .collect();
    let split = GridLayout {
        cts,
        channels: 1,
        height: 40,
        width: 40,
        row_step: 40,
        col_step: 1,
        places: vec![ChannelPlace { ct: 0, base: 0 }],
        replica_period: 1024,
    };
    let e = lower_conv_hft(&mut b10, &split, &g, &w, &[], "conv_big").unwrap_err();
    let msg = e.to_string();
    assert!(msg.contains("conv_big") && msg.contains("64 x 64"), "{msg}");
}

#[test]
fn hft_cost_counts_the_emitted_instructions() {
    let g = geom(2, 10, 15, 3, 3, 2, [1; 4]);
    let p = params(12);
    let w = Tensor::new(vec![3, 2, 3, 3], pseudo_random(4, 54)).unwrap();
    let bias = pseudo_random(5, 3);
    let (predicted, outputs) = hft_cost(&g, &w, &p, 8, &bias, "c").unwrap();
    // 3 output channels in 16 x 32 grids, 8 per 2^12-slot ciphertext: one output ciphertext.
    assert_eq!(outputs, 1);
    // The same lowering emitted here, counted by hand.
    let mut b = CircuitBuilder::new(scratch_plan(&p));
    let input = dense_chw_input(&mut b, 2, 10, 15).unwrap();
    lower_conv_hft(&mut b, &input, &g, &w, &bias, "c").unwrap();
    let plan = b.finish();
    let count = |f: fn(&CtOp) -> bool| plan.instrs.iter().filter(|i| f(&i.op)).count();
    assert_eq!(
        predicted.rotations,
        count(|o| matches!(o, CtOp::Rotate { .. } | CtOp::Conjugate { .. }))
    );
    assert_eq!(
        predicted.ct_pt_mults,
        count(|o| matches!(o, CtOp::MulPlain { .. }))
    );
    assert_eq!(
        predicted.instructions,
        count(|o| !matches!(o, CtOp::Input { .. }))
    );
    // Dense input: the gather level, the DFT levels of the 16 x 32 grid (padded 12 x 17), the
    // spectrum level and the inverse levels.
    let grid_stages = (16usize.trailing_zeros() + 32usize.trailing_zeros()) as usize;
    let levels = grid_stages.div_ceil(fhec_compiler::lower::hft::STAGES_PER_LEVEL) as u32;
    assert_eq!(predicted.depth, 1 + levels + 1 + levels);
    // Seconds: every instruction priced at 8 minus its depth; at least the rotations at full price
    // of the lowest level used, at most all at the top level.
    let t = CostTable::new(&p);
    let low = t.rotate(8 - predicted.depth) * 0.4 * predicted.rotations as f64;
    let high = t.rotate(8) * (predicted.instructions + predicted.rescales) as f64;
    assert!(predicted.seconds > low && predicted.seconds < high);
}

/// Per convolution of a bundled model, the select-conv figures at N16_L30 (2^15 slots).
fn conv_choices(model: &str) -> Vec<fhec_compiler::state::ConvChoice> {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../models")
        .join(model)
        .join("navigation.onnx");
    let graph = fhec_onnx::import_file(&path).unwrap();
    let opts = fhec_compiler::testutil::options("N16_L30", 10).unwrap();
    let passes = ["fold-batchnorm", "fold-affine", "select-conv"];
    let (state, _) =
        fhec_compiler::run_pipeline(graph, opts, Vec::new(), Some(&passes), false).unwrap();
    let choices: Vec<_> = state.conv_choices.values().cloned().collect();
    for c in &choices {
        println!(
            "{model} {}: hft {:?} s, packed {:?} s; {}",
            c.node, c.hft_seconds, c.packed_seconds, c.note
        );
    }
    choices
}

#[test]
fn full_model_conv1_cost_figures() {
    // The full DRL-Nav conv1 (1x50x150 -> 32x22x72, 8x8, stride 2) at 2^15 slots. HFT: 64 x 256
    // grids, two per ciphertext, so 16 output ciphertexts each with its own inverse 2-D DFT (14
    // radix-2 stages in 5 levels) and conjugation; packed: one rotation per kernel tap (BSGS) into
    // the stride-gapped output. HFT must come out dearer (the figures are printed with --nocapture).
    let choices = conv_choices("full");
    let conv1 = &choices[0];
    let hft = conv1.hft_seconds.expect("conv1 fits the HFT lowering");
    let packed = conv1
        .packed_seconds
        .expect("conv1 fits the packed lowering");
    assert!(hft > packed, "{conv1:?}");
    assert!(hft > 10.0 && hft < 1000.0, "{hft}");
}

#[test]
fn small_model_conv_cost_figures() {
    // Where both fit, both figures are reported and positive.
    for c in conv_choices("small") {
        if let (Some(h), Some(p)) = (c.hft_seconds, c.packed_seconds) {
            assert!(h > 0.0 && p > 0.0, "{c:?}");
        }
    }
}

#[test]
fn hft_plan_survives_the_scheduling_passes() {
    // The lowering's ops (complex constants, conjugation, hoisted rotations) through relinearize,
    // collect-rotations, manage-scales and liveness: the managed plan verifies, its depth is the
    // lowering's, and it still computes the convolution.
    let g = geom(2, 6, 6, 3, 3, 1, [1; 4]);
    let opts = fhec_compiler::testutil::options("TEST_INSECURE_N12_L8", 8).unwrap();
    let mut b = CircuitBuilder::new(scratch_plan(&opts.params));
    let input = dense_chw_input(&mut b, 2, 6, 6).unwrap();
    b.plan.inputs = vec![input.signature("x", &[2, 6, 6])];
    let w = Tensor::new(vec![3, 2, 3, 3], pseudo_random(8, 54)).unwrap();
    let bias = pseudo_random(9, 3);
    let out = lower_conv_hft(&mut b, &input, &g, &w, &bias, "conv").unwrap();
    b.plan.outputs = vec![out.signature("y", &[3, 6, 6])];
    let expected_depth = lowering_cost(&b.plan.instrs, &[], &CostTable::new(&opts.params), 8).depth;
    // The tensor graph the plan implements (the passes verify it after each).
    let mut graph = fhec_ir::Graph::new();
    let xv = graph.add_input("x", vec![1, 2, 6, 6]);
    let conv = fhec_ir::Op::Conv {
        weight: w.clone(),
        bias: bias.clone(),
        strides: [1, 1],
        pads: [1; 4],
        dilations: [1, 1],
    };
    let yv = graph.add_node("conv", conv, &[xv]).unwrap();
    graph.add_output("y", yv).unwrap();
    let mut state = fhec_compiler::CompileState::new(graph, opts, Vec::new());
    state.plan = Some(b.finish());
    let passes = fhec_compiler::pass::passes_by_name(&[
        "relinearize",
        "collect-rotations",
        "manage-scales",
        "liveness",
    ])
    .unwrap();
    fhec_compiler::pass::run_passes(&mut state, &passes, |_, _| {}).unwrap();
    let plan = state.plan.unwrap();
    let summary = fhec_ir::plan::verify(&plan).unwrap();
    assert_eq!(summary.depth_used, expected_depth);
    assert!(plan.needs_conjugation);
    let x = pseudo_random(10, 72);
    let want = conv_direct(&g, &w, &bias, &x);
    let got = simulate(&plan, &[x]).unwrap().outputs.remove(0);
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (a, w) in got.iter().zip(&want) {
        assert!((a - w).abs() <= REL_TOL * scale, "{a} vs {w}");
    }
}

#[test]
fn hft_and_packed_lowerings_chain_both_ways() {
    // The packed lowering's multiplexed gapped output (lanes) into HFT, and HFT's output into the
    // packed lowering: each reads the other's GridLayout as is.
    use fhec_compiler::lower::conv::lower_conv_gapped;
    let slots_log = 12;
    let ga = geom(2, 12, 12, 4, 3, 2, [1; 4]);
    let gb = geom(4, ga.out_h(), ga.out_w(), 3, 3, 1, [1; 4]);
    let wa = Tensor::new(vec![4, 2, 3, 3], pseudo_random(11, 72)).unwrap();
    let wb = Tensor::new(vec![3, 4, 3, 3], pseudo_random(12, 108)).unwrap();
    let (ba, bb) = (pseudo_random(13, 4), pseudo_random(14, 3));
    let x = pseudo_random(15, 2 * 144);
    let want = conv_direct(&gb, &wb, &bb, &conv_direct(&ga, &wa, &ba, &x));
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for hft_first in [false, true] {
        let mut b = CircuitBuilder::new(scratch_plan(&params(slots_log)));
        let input = dense_chw_input(&mut b, 2, 12, 12).unwrap();
        b.plan.inputs = vec![input.signature("x", &[2, 12, 12])];
        let out = if hft_first {
            let mid = lower_conv_hft(&mut b, &input, &ga, &wa, &ba, "a").unwrap();
            lower_conv_gapped(&mut b, &mid, &gb, &wb, &bb, 1.0, "b").unwrap()
        } else {
            let mid = lower_conv_gapped(&mut b, &input, &ga, &wa, &ba, 1.0, "a").unwrap();
            let before = b.plan.instrs.len();
            let out = lower_conv_hft(&mut b, &mid, &gb, &wb, &bb, "b").unwrap();
            // The lanes are adopted: the gather is one masked rotation per input channel (4), plus
            // the DFT, spectrum and inverse products; a per-element gather would add 144.
            let c = lowering_cost(
                &b.plan.instrs[before..],
                &[],
                &CostTable::new(&params(slots_log)),
                8,
            );
            let grid = fhec_compiler::lower::hft::GridGeometry {
                slots: 1 << slots_log,
                lx: 8,
                ly: 8,
                col_step: mid.col_step,
                row_step: mid.row_step,
            };
            let dft: usize = grid
                .dft_levels(false)
                .iter()
                .chain(&grid.dft_levels(true))
                .map(|t| t.diags.len())
                .sum();
            assert!(
                c.ct_pt_mults <= 4 + dft * 2 + 16 * 4,
                "{} products (DFT levels {dft} diagonals)",
                c.ct_pt_mults
            );
            out
        };
        b.plan.outputs = vec![out.signature("y", &[3, gb.out_h(), gb.out_w()])];
        let plan = b.finish();
        let got = simulate(&plan, std::slice::from_ref(&x))
            .unwrap()
            .outputs
            .remove(0);
        for (a, w) in got.iter().zip(&want) {
            assert!(
                (a - w).abs() <= REL_TOL * scale,
                "hft first {hft_first}: {a} vs {w}"
            );
        }
    }
}

#[test]
fn conv_hft_on_a_fixture_simulates_within_the_packed_error() {
    // cnn_opset13 (3x24x32 -> conv 3x3 s1 -> ReLU -> conv 5x5 s2 -> ReLU -> conv 3x3 s2 -> ...)
    // compiled with every convolution by HFT and by the packed lowering (bootstrapping declared, as
    // the differential test does). The convolutions are exact in both; the error is the ReLU
    // approximations', so HFT must land within the packed plan's error (x2 for the different ReLU
    // scaling: packed divides the conv weights by the ReLU bound, HFT scales after the conv).
    let fx = fhec_tests::load_model_fixture("cnn_opset13").unwrap();
    let frames: Vec<Vec<Tensor>> = fhec_ir::split_frames(&fx.graph, &fx.input)
        .unwrap()
        .into_iter()
        .map(|t| vec![t])
        .collect();
    let compile_with = |conv| {
        let mut opts = fhec_compiler::testutil::options("N16_L30", 10).unwrap();
        opts.bootstrap = Some(fhec_ir::plan::BootstrapSpec::new(24, 0, 1.0));
        opts.conv = conv;
        fhec_compiler::compile(fx.graph.clone(), opts, frames.clone(), None, false).unwrap()
    };
    // Auto takes packed where it fits; the note still names the lowering predicted cheaper.
    let auto = compile_with(fhec_compiler::ConvStrategy::Auto);
    for c in &auto.report.convolutions {
        println!("auto {}: {} ({})", c.node, c.lowering, c.note);
        assert_eq!(c.lowering, "packed", "{c:?}");
        assert!(c.note.contains("predicted cheaper: "), "{c:?}");
    }
    let hft = compile_with(fhec_compiler::ConvStrategy::Hft);
    let packed = compile_with(fhec_compiler::ConvStrategy::Packed);
    assert!(hft.report.convolutions.iter().all(|c| c.lowering == "hft"));
    assert!(packed
        .report
        .convolutions
        .iter()
        .all(|c| c.lowering == "packed"));
    let max_err = |out: &fhec_compiler::CompileOutput| {
        frames.iter().fold(0.0f64, |m, f| {
            let reference = fhec_ir::interpret(&fx.graph, f).unwrap();
            let sim = simulate(&out.plan, &[f[0].data.clone()]).unwrap();
            reference
                .iter()
                .zip(&sim.outputs)
                .fold(m, |m, (r, s)| m.max(fhec_tests::max_abs_diff(&r.data, s)))
        })
    };
    let (e_hft, e_packed) = (max_err(&hft), max_err(&packed));
    println!(
        "cnn_opset13: max error hft {e_hft:.3e} (depth {}, {} bootstraps), packed {e_packed:.3e} (depth {}, {} bootstraps)",
        hft.report.depth_needed, hft.report.bootstraps, packed.report.depth_needed, packed.report.bootstraps
    );
    assert!(
        e_hft <= 2.0 * e_packed + 1e-9,
        "hft {e_hft:e} vs packed {e_packed:e}"
    );
    // Both within the bound the compiler predicts for them.
    assert!(e_hft <= 2.0 * hft.report.predicted_output_max_abs_error + 1e-12);
}

#[test]
fn hft_conv_runs_encrypted() {
    // A 2x6x6 -> 3x6x6 (3x3, pad 1) convolution by HFT through the pipeline and the CKKS executor at
    // TEST_INSECURE_N12_L8: real rotations, the conjugation key and complex plaintexts.
    use fhec_runtime::ckks::Parameters;
    use fhec_runtime::exec::{
        encrypt_inputs, generate_keys, ExecOptions, PlanDecryptor, PlanExecutor,
    };
    let g = geom(2, 6, 6, 3, 3, 1, [1; 4]);
    let w = Tensor::new(vec![3, 2, 3, 3], pseudo_random(21, 54)).unwrap();
    let bias = pseudo_random(22, 3);
    let mut graph = fhec_ir::Graph::new();
    let xv = graph.add_input("x", vec![1, 2, 6, 6]);
    let conv = fhec_ir::Op::Conv {
        weight: w.clone(),
        bias: bias.clone(),
        strides: [1, 1],
        pads: [1; 4],
        dilations: [1, 1],
    };
    let yv = graph.add_node("conv", conv, &[xv]).unwrap();
    graph.add_output("y", yv).unwrap();
    let mut opts = fhec_compiler::testutil::options("TEST_INSECURE_N12_L8", 8).unwrap();
    opts.conv = fhec_compiler::ConvStrategy::Hft;
    let cal = fhec_compiler::testutil::frames(&[1, 2, 6, 6], 4, 5, 1.0).unwrap();
    let out = fhec_compiler::compile(graph, opts, cal, None, false).unwrap();
    let plan = &out.plan;
    assert!(plan.needs_conjugation);
    let params = Parameters::new(
        &plan.params,
        fhec_ir::ckks_params::AllowInsecure::YesForTestsOnly,
    )
    .unwrap();
    let keys = generate_keys(plan, &params, None).unwrap();
    let decryptor = PlanDecryptor::new(&params, keys.secret).unwrap();
    let executor = PlanExecutor::new(plan, &params, keys.eval).unwrap();
    let x = pseudo_random(23, 72);
    let cts = encrypt_inputs(plan, &params, &keys.public, std::slice::from_ref(&x)).unwrap();
    let run = executor.run(cts, &ExecOptions::default()).unwrap();
    let got = decryptor
        .decrypt_tensor(&plan.outputs[0], &run.outputs[0])
        .unwrap();
    let want = conv_direct(&g, &w, &bias, &x);
    let err = got
        .iter()
        .zip(&want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    println!("hft conv encrypted at N=2^12: max error {err:.3e}");
    // Encryption noise only: scale 2^40 at N = 2^12 leaves about 2^-25 per op; the DFTs sum a few
    // hundred terms of magnitude up to ~10 through 6 levels of products and ~80 key switches (measured
    // 5e-8, about 2^-24). 2^-18 (3.8e-6) leaves room for other keys and still catches a wrong
    // rotation, twiddle or conjugation (errors of order 1).
    assert!(err < 2f64.powi(-18), "decrypted vs direct: {err:e}");
}
