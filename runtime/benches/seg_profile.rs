//! Where tract spends its time on a network file (`seg.onnx` by default, `--file pose.onnx`):
//! every node of the optimised plan timed over repeated runs, summed by operator, largest first.
//!
//! `cargo bench -p kreisel-runtime --bench seg_profile -- [--models NETS_DIR] [--file NAME]
//! [--runs N] [--top K]`
//! (`--models` defaults to `models/zoo`).

use kreisel_models::onnx::INPUT_NAME;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;
use tract_onnx::prelude::*;

fn arg(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
}

fn main() -> TractResult<()> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let models = arg("--models").map_or(root.join("models/zoo"), PathBuf::from);
    let runs: usize = arg("--runs").and_then(|v| v.parse().ok()).unwrap_or(20);
    let top: usize = arg("--top").and_then(|v| v.parse().ok()).unwrap_or(25);
    let path = models.join(arg("--file").unwrap_or_else(|| "seg.onnx".into()));
    let bytes = std::fs::read(&path).expect("the network file");
    let meta = kreisel_runtime::net::read_metadata(&path, &bytes).expect("metadata");
    let (w, h) = (meta.input.width as usize, meta.input.height as usize);
    let plan = tract_onnx::onnx()
        .model_for_read(&mut std::io::Cursor::new(&bytes))?
        .with_input_names([INPUT_NAME])?
        .with_input_fact(0, f32::fact([1, 3, h, w]).into())?
        .into_optimized()?
        .into_runnable()?;
    let input: Tensor =
        tract_ndarray::Array4::<f32>::from_shape_fn((1, 3, h, w), |(_, c, y, x)| {
            ((c * 31 + y * 7 + x * 3) % 17) as f32 / 8.0 - 1.0
        })
        .into();
    let mut state = plan.spawn()?;
    for _ in 0..3 {
        state.run(tvec!(input.clone().into()))?;
    }
    let mut per_node: BTreeMap<usize, (String, String, f64)> = BTreeMap::new();
    let t = Instant::now();
    for _ in 0..runs {
        state.run_plan_with_eval(tvec!(input.clone().into()), |ctx, st, node, inputs| {
            let t = Instant::now();
            let out = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
            let e = per_node
                .entry(node.id)
                .or_insert_with(|| (node.op().name().to_string(), node.name.clone(), 0.0));
            e.2 += t.elapsed().as_secs_f64() * 1e3;
            out
        })?;
    }
    let total = t.elapsed().as_secs_f64() * 1e3 / runs as f64;
    let mut by_op: BTreeMap<String, (usize, f64)> = BTreeMap::new();
    for (op, _, ms) in per_node.values() {
        let e = by_op.entry(op.clone()).or_insert((0, 0.0));
        e.0 += 1;
        e.1 += ms / runs as f64;
    }
    let mut ops: Vec<_> = by_op.into_iter().collect();
    ops.sort_by(|a, b| b.1 .1.total_cmp(&a.1 .1));
    println!(
        "{} at {w}×{h}: {total:.2} ms per run (mean of {runs}), {} nodes",
        path.display(),
        per_node.len()
    );
    println!(
        "  {:<28} {:>6} {:>9} {:>6}",
        "operator", "nodes", "ms", "share"
    );
    let sum: f64 = ops.iter().map(|o| o.1 .1).sum();
    for (op, (n, ms)) in &ops {
        println!("  {op:<28} {n:>6} {ms:>9.3} {:>5.1}%", 100.0 * ms / sum);
    }
    let mut nodes: Vec<_> = per_node.values().collect();
    nodes.sort_by(|a, b| b.2.total_cmp(&a.2));
    println!("  slowest nodes:");
    for (op, name, ms) in nodes.iter().take(top) {
        println!("    {:>8.3} ms  {op:<22} {name}", ms / runs as f64);
    }
    Ok(())
}
