//! The deterministic text form of a plan (what snapshot tests record). Constants are summarised, not
//! dumped: label, kind, period, nonzeros and L2 norm.

use std::fmt::Write;

use super::format::{ConstData, CtOp, PackedCt, Plan, SlotRun, TensorSignature};

/// A float with at most 6 decimals, trailing zeros removed (`40`, `0.5`, `-1.25e-7` stays short).
pub fn fmt_num(x: f64) -> String {
    if x == 0.0 {
        return "0".to_string();
    }
    if x.abs() < 1e-4 || x.abs() >= 1e9 {
        return format!("{x:.6e}");
    }
    let s = format!("{x:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

fn fmt_runs(runs: &[SlotRun]) -> String {
    let parts: Vec<String> = runs
        .iter()
        .map(|r| {
            format!(
                "s{}+{}k<-e{}+{}k x{}",
                r.slot_start, r.slot_step, r.element_start, r.element_step, r.count
            )
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

fn fmt_packed(c: &PackedCt) -> String {
    format!(
        "{} L{} s{} period {} {}",
        c.value,
        c.level,
        fmt_num(c.log_scale),
        c.period,
        fmt_runs(&c.runs)
    )
}

fn fmt_sig(out: &mut String, kind: &str, s: &TensorSignature) {
    let _ = writeln!(out, "{kind} \"{}\" {:?}:", s.name, s.shape);
    for c in &s.cts {
        let _ = writeln!(out, "  {}", fmt_packed(c));
    }
}

/// Compresses a list of integers into runs `a..=b` where consecutive.
fn fmt_int_list(v: &[i64]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1] == v[j] + 1 {
            j += 1;
        }
        parts.push(if j > i {
            format!("{}..={}", v[i], v[j])
        } else {
            v[i].to_string()
        });
        i = j + 1;
    }
    format!("[{}]", parts.join(", "))
}

/// Renders the plan.
pub fn print_plan(plan: &Plan) -> String {
    let mut out = String::new();
    let p = &plan.params;
    let _ = writeln!(
        out,
        "plan v{} \"{}\" fingerprint {}",
        plan.format_version, plan.model_name, plan.model_fingerprint
    );
    let _ = writeln!(
        out,
        "params log_n {} log_q {:?} log_p {:?} log_scale {} slots {} secret {:?}",
        p.log_n, p.log_q, p.log_p, p.log_default_scale, plan.slots, p.secret
    );
    match &plan.bootstrap {
        Some(b) => {
            let _ = writeln!(
                out,
                "bootstrap output_level {} min_input_level {} max_abs_input {}",
                b.output_level,
                b.min_input_level,
                fmt_num(b.max_abs_input)
            );
        }
        None => {
            let _ = writeln!(out, "bootstrap none");
        }
    }
    for s in &plan.inputs {
        fmt_sig(&mut out, "input", s);
    }
    for (i, c) in plan.constants.iter().enumerate() {
        let (kind, nz, l2) = match &c.data {
            ConstData::Real(v) => (
                "real".to_string(),
                v.iter().filter(|x| **x != 0.0).count(),
                v.iter().map(|x| x * x).sum::<f64>().sqrt(),
            ),
            ConstData::Complex { re, im } => (
                "complex".to_string(),
                re.iter()
                    .zip(im)
                    .filter(|(a, b)| **a != 0.0 || **b != 0.0)
                    .count(),
                re.iter()
                    .zip(im)
                    .map(|(a, b)| a * a + b * b)
                    .sum::<f64>()
                    .sqrt(),
            ),
            ConstData::Runs { runs, .. } => {
                let v = c.data.expand();
                (
                    format!("runs {}", runs.len()),
                    v.iter().filter(|x| x.re != 0.0).count(),
                    v.iter().map(|x| x.re * x.re).sum::<f64>().sqrt(),
                )
            }
        };
        let _ = writeln!(
            out,
            "const c{i} \"{}\" {kind} len {} nz {nz} l2 {}",
            c.label,
            c.data.len(),
            fmt_num(l2)
        );
    }
    let _ = writeln!(
        out,
        "rotations {} conjugation {}",
        fmt_int_list(&plan.rotations),
        plan.needs_conjugation
    );
    for ins in &plan.instrs {
        let args = match &ins.op {
            CtOp::Input { input, ct } => format!("{input}.{ct}"),
            CtOp::Rotate { x, steps, hoist } => match hoist {
                Some(h) => format!("{x} {steps} h{h}"),
                None => format!("{x} {steps}"),
            },
            CtOp::Add { a, b } | CtOp::Sub { a, b } | CtOp::MulCt { a, b } => format!("{a}, {b}"),
            CtOp::AddPlain { x, c } => format!("{x}, {c}"),
            CtOp::MulPlain { x, c, pt_log_scale } => {
                format!("{x}, {c} @s{}", fmt_num(*pt_log_scale))
            }
            CtOp::AddConst { x, value } => format!("{x}, {}", fmt_num(*value)),
            CtOp::MulConst {
                x,
                value,
                pt_log_scale,
            } => format!("{x}, {} @s{}", fmt_num(*value), fmt_num(*pt_log_scale)),
            CtOp::DropLevel { x, levels } => format!("{x} {levels}"),
            CtOp::Bootstrap { x, .. } => match ins.op.bootstrap_slots() {
                Some(n) => format!("{x} slots {n}"),
                None => x.to_string(),
            },
            CtOp::Conjugate { x }
            | CtOp::Neg { x }
            | CtOp::Relinearize { x }
            | CtOp::Rescale { x } => x.to_string(),
        };
        let mut line = format!("{} = {} {}", ins.out, ins.op.name(), args);
        let pad = 44usize.saturating_sub(line.len());
        line.push_str(&" ".repeat(pad));
        let _ = write!(line, " L{} s{}", ins.level, fmt_num(ins.log_scale));
        if let Some(n) = ins.node.and_then(|n| plan.nodes.get(n as usize)) {
            let _ = write!(line, " ; {n}");
        }
        if !ins.free_after.is_empty() {
            let freed: Vec<String> = ins.free_after.iter().map(ToString::to_string).collect();
            let _ = write!(line, " ; free {}", freed.join(" "));
        }
        let _ = writeln!(out, "{line}");
    }
    for s in &plan.outputs {
        fmt_sig(&mut out, "output", s);
    }
    for b in &plan.blocks {
        let cts: Vec<String> = b.tensor.cts.iter().map(|c| c.value.to_string()).collect();
        let _ = writeln!(
            out,
            "block \"{}\" <- node \"{}\" {:?}: {}",
            b.name,
            b.ir_node,
            b.tensor.shape,
            cts.join(" ")
        );
    }
    for d in &plan.domains {
        let _ = writeln!(
            out,
            "domain \"{}\" [{}, {}] on {}",
            d.what,
            fmt_num(d.lo),
            fmt_num(d.hi),
            d.value
        );
    }
    out
}
