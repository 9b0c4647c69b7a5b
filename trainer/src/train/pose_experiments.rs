//! `kreisel train pose-experiments`: the thesis's pose evaluation (7.1) rerun on one dataset,
//! every table beside the thesis's numbers.
//!
//! All runs share one feature cache (`OUT/pose_features/`) and one budget of epochs each;
//! every run's report is kept (`OUT/runs/<name>.json`). What each experiment runs:
//!
//! | experiment | runs | thesis |
//! | --- | --- | --- |
//! | `blocks` | multi / single block, trained and validated without occlusion, then with | tables 7.1–7.4 |
//! | `occlusion` | (the `blocks` runs with occlusion) errors by occluded fraction | figures 7.7–7.8 |
//! | `orientations` | 24 / 36 / 60 in-plane samples per view | figure 7.1 |
//! | `scaling` | `x, y` in `[-1, 1]` against pixels of the crop | table 7.5 |
//! | `unseen` | single block without the last drill, tested on it | table 7.6 |
//! | `invariance` | rotation targets canonical over the symmetry against the true ones | table 7.7 |
//! | `retain` | a new object added: retained (+ copied) weights against training from scratch | figures 7.22–7.26 |
//!
//! Translation errors are pixels at the thesis's 320-px crop scale; quaternion norms are
//! printed ·10⁻² as the thesis prints them.

use super::checkpoint::save_weights;
use super::curves::{render, Panel, Series};
use super::pose::{
    figures, per_class, prepare, train_prepared_from, LossForm, Occlusion, PoseReport,
    PoseTrainConfig, SampleError,
};
use crate::error::{Result, TrainError};
use crate::synth::run::Progress;
use crate::synth::Split;
use kreisel_hal::fsutil::{write_atomic, write_json_atomic, write_png_atomic};
use kreisel_models::pose::{PoseBlocks, XyScaling};
use std::fmt::Write as _;
use std::path::Path;

/// What `kreisel train pose-experiments` runs.
#[derive(Debug, Clone)]
pub struct ExperimentConfig {
    /// Epochs of each run.
    pub epochs: u32,
    pub input_px: u32,
    /// The refine block the heads read.
    pub feature_level: u8,
    pub seed: u64,
    pub batch: usize,
    /// Experiments to run (all when empty).
    pub only: Vec<String>,
}

/// The experiments, in the order they run.
pub const EXPERIMENTS: [&str; 7] = [
    "blocks",
    "occlusion",
    "orientations",
    "scaling",
    "unseen",
    "invariance",
    "retain",
];

fn f(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{v:.2}"))
}

fn f100(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{:.2}", v * 100.0))
}

/// Writes a Markdown table.
fn table(md: &mut String, head: &[&str], rows: &[Vec<String>]) {
    let _ = writeln!(md, "| {} |", head.join(" | "));
    let _ = writeln!(md, "|{}", " --- |".repeat(head.len()));
    for r in rows {
        let _ = writeln!(md, "| {} |", r.join(" | "));
    }
    md.push('\n');
}

/// A run's report and its errors on every validation sample.
#[derive(Clone)]
struct Run {
    report: PoseReport,
    errors: Vec<SampleError>,
}

/// Runs the experiments of `config.only` (all by default) and writes `out/report.md`; returns
/// a one-line summary.
pub fn run_experiments(
    dataset: &Path,
    seg: &Path,
    out: &Path,
    config: &ExperimentConfig,
    progress: &dyn Progress,
) -> Result<String> {
    for o in &config.only {
        if !EXPERIMENTS.contains(&o.as_str()) {
            return Err(TrainError::invalid(
                "only",
                format!("`{o}`: one of {EXPERIMENTS:?}"),
            ));
        }
    }
    if config.epochs == 0 {
        return Err(TrainError::invalid("epochs", "at least 1"));
    }
    let wants = |e: &str| config.only.is_empty() || config.only.iter().any(|o| o == e);
    std::fs::create_dir_all(out.join("runs")).map_err(|e| TrainError::file("create", out, e))?;
    let report_path = out.join("report.md");
    if report_path.is_file() {
        std::fs::remove_file(&report_path)
            .map_err(|e| TrainError::file("remove", &report_path, e))?;
    }
    let prepared = prepare(
        dataset,
        seg,
        &out.join("pose_features"),
        config.input_px,
        config.feature_level,
        PoseTrainConfig::default().upright,
        PoseTrainConfig::default().background,
        None,
        progress,
    )?;
    let classes = prepared.set.classes.clone();
    let base = PoseTrainConfig {
        seed: config.seed,
        epochs: Some(config.epochs),
        input_px: config.input_px,
        feature_level: config.feature_level,
        batch: config.batch,
        ..PoseTrainConfig::default()
    };
    let started = std::time::Instant::now();
    let mut runs: Vec<(String, Run)> = Vec::new();
    let mut run = |name: &str, c: &PoseTrainConfig, start: Option<&Path>| -> Result<Run> {
        if let Some((_, r)) = runs.iter().find(|(n, _)| n == name) {
            return Ok(r.clone());
        }
        progress.note(&format!("pose experiment run `{name}`"));
        let trained = train_prepared_from(&prepared, c, start, progress)?;
        write_json_atomic(
            &out.join("runs").join(format!("{name}.json")),
            &trained.report,
        )?;
        save_weights(
            &trained.head,
            &out.join("runs").join(format!("{name}.safetensors")),
        )?;
        let r = Run {
            report: trained.report,
            errors: trained.errors,
        };
        runs.push((name.to_string(), r.clone()));
        Ok(r)
    };
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Pose experiments (thesis 7.1)\n\nDataset `{}`, segmentation features of `{}`, crop {} px (errors at the thesis's 320-px scale), {} epochs per run, seed {}. Made by `kreisel train pose-experiments`; each run's report is in `runs/`.\n",
        dataset.display(),
        seg.display(),
        config.input_px,
        config.epochs,
        config.seed
    );
    let names: Vec<String> = classes[1..].to_vec();

    if wants("blocks") || wants("occlusion") {
        let mut variants = Vec::new();
        for occ in [Occlusion::Without, Occlusion::All] {
            for blocks in [PoseBlocks::Multi, PoseBlocks::Single] {
                let name = format!(
                    "{}_{}",
                    if blocks == PoseBlocks::Multi {
                        "multi"
                    } else {
                        "single"
                    },
                    if occ == Occlusion::All {
                        "occluded"
                    } else {
                        "clean"
                    }
                );
                let c = PoseTrainConfig {
                    blocks,
                    train_occlusion: occ,
                    ..base.clone()
                };
                variants.push((name.clone(), run(&name, &c, None)?));
            }
        }
        if wants("blocks") {
            // Thesis averages (tables 7.1–7.4): train / val, multi / single.
            let thesis = [
                (
                    "without occlusion",
                    [2.31, 4.67, 3.51, 5.47],
                    [1.87, 2.99, 3.93, 4.97],
                    [1.78, 3.39, 3.02, 4.82],
                ),
                (
                    "with occlusion",
                    [6.04, 5.92, 7.46, 7.17],
                    [4.12, 2.99, 6.03, 5.22],
                    [4.69, 3.36, 6.04, 5.02],
                ),
            ];
            for (k, (title, tt, tq, ta)) in thesis.iter().enumerate() {
                let (m, s) = (&variants[2 * k].1.report, &variants[2 * k + 1].1.report);
                let _ = writeln!(
                    md,
                    "## Single vs multi block, {title} (tables {})\n",
                    if k == 0 { "7.1, 7.2" } else { "7.3, 7.4" }
                );
                let mut rows = Vec::new();
                for n in &names {
                    let (mt, st) = (m.train_per_class.get(n), s.train_per_class.get(n));
                    let (mv, sv) = (m.per_class.get(n), s.per_class.get(n));
                    rows.push(vec![
                        n.clone(),
                        f(mt.and_then(|x| x.median_px)),
                        f(st.and_then(|x| x.median_px)),
                        f(mv.and_then(|x| x.all.median_px)),
                        f(sv.and_then(|x| x.all.median_px)),
                        f100(mv.and_then(|x| x.all.median_quat_norm)),
                        f100(sv.and_then(|x| x.all.median_quat_norm)),
                        f(mv.and_then(|x| x.all.median_deg)),
                        f(sv.and_then(|x| x.all.median_deg)),
                    ]);
                }
                rows.push(vec![
                    "**Kreisel, all**".into(),
                    f(m.train_overall.median_px),
                    f(s.train_overall.median_px),
                    f(m.overall.all.median_px),
                    f(s.overall.all.median_px),
                    f100(m.overall.all.median_quat_norm),
                    f100(s.overall.all.median_quat_norm),
                    f(m.overall.all.median_deg),
                    f(s.overall.all.median_deg),
                ]);
                rows.push(vec![
                    "*thesis, average*".into(),
                    format!("{:.2}", tt[0]),
                    format!("{:.2}", tt[1]),
                    format!("{:.2}", tt[2]),
                    format!("{:.2}", tt[3]),
                    format!("{:.2}", tq[2]),
                    format!("{:.2}", tq[3]),
                    format!("{:.2}", ta[2]),
                    format!("{:.2}", ta[3]),
                ]);
                table(
                    &mut md,
                    &[
                        "object",
                        "train px multi",
                        "train px single",
                        "val px multi",
                        "val px single",
                        "val quat ·10⁻² multi",
                        "val quat ·10⁻² single",
                        "val deg multi",
                        "val deg single",
                    ],
                    &rows,
                );
                let _ = writeln!(
                    md,
                    "Training-split angles (multi / single): Kreisel {} / {}°, thesis {:.2} / {:.2}°.\n",
                    f(m.train_overall.median_deg),
                    f(s.train_overall.median_deg),
                    ta[0],
                    ta[1]
                );
            }
        }
        if wants("occlusion") {
            let edges = [0.0, 1e-9, 0.1, 0.2, 0.3, 0.4, 0.5];
            let bin_of = |o: f64| {
                edges
                    .windows(2)
                    .position(|w| o >= w[0] && o < w[1])
                    .unwrap_or(5)
            };
            let mut px_series = Vec::new();
            let mut deg_series = Vec::new();
            let mut rows = Vec::new();
            for (name, r) in &variants[2..] {
                let mut px = Vec::new();
                let mut deg = Vec::new();
                for b in 0..6 {
                    let e: Vec<&SampleError> = r
                        .errors
                        .iter()
                        .filter(|e| bin_of(e.occlusion) == b)
                        .collect();
                    let fig = figures(&e);
                    let centre = if b == 0 {
                        0.0
                    } else {
                        (edges[b] + edges[b + 1]) / 2.0 * 100.0
                    };
                    if let (Some(p), Some(d)) = (fig.median_px, fig.median_deg) {
                        px.push((centre, p));
                        deg.push((centre, d));
                    }
                    rows.push(vec![
                        name.clone(),
                        if b == 0 {
                            "0".into()
                        } else {
                            format!("{:.0}–{:.0} %", edges[b] * 100.0, edges[b + 1] * 100.0)
                        },
                        fig.samples.to_string(),
                        f(fig.median_px),
                        f(fig.median_deg),
                    ]);
                }
                px_series.push((name.clone(), px));
                deg_series.push((name.clone(), deg));
            }
            let _ = writeln!(md, "## Error against occlusion (figures 7.7, 7.8)\n\nValidation samples of the runs trained with occlusion, by the fraction of the object hidden. The thesis: errors grow about linearly with occlusion, the single block less. Curves: `occlusion.png`.\n");
            table(
                &mut md,
                &["run", "occluded", "samples", "median px", "median deg"],
                &rows,
            );
            let colours = [[30, 90, 200], [200, 40, 40]];
            let series = |s: &[(String, Points)]| -> Vec<Curve> {
                s.iter()
                    .zip(colours)
                    .map(|((n, p), c)| (n.clone(), c, p.clone()))
                    .collect()
            };
            write_png_atomic(
                &out.join("occlusion.png"),
                &curves_png(&[
                    (
                        "median centre error [px] by occlusion",
                        "occluded fraction [%]",
                        series(&px_series),
                    ),
                    (
                        "median rotation error [deg] by occlusion",
                        "occluded fraction [%]",
                        series(&deg_series),
                    ),
                ]),
            )?;
        }
    }

    if wants("orientations") {
        // The in-plane samples each view of the set holds: a K at or above it keeps the whole
        // set, the same run as the last row's.
        let held = prepared
            .set
            .samples(Split::Train)
            .iter()
            .map(|s| prepared.set.record(*s).rotation_index.saturating_add(1))
            .max()
            .unwrap_or(0);
        let mut rows = Vec::new();
        let mut left_out = Vec::new();
        for k in [24u32, 36, 60] {
            if k < 60 && k >= held {
                left_out.push(k.to_string());
                continue;
            }
            let c = PoseTrainConfig {
                per_view: (k < 60).then_some(k),
                ..base.clone()
            };
            let name = if k == 60 {
                "multi_occluded".to_string()
            } else {
                format!("multi_k{k}")
            };
            let r = run(&name, &c, None)?;
            rows.push(vec![
                if k == 60 && held < 60 {
                    format!("{held} (all the set holds)")
                } else {
                    k.to_string()
                },
                r.report.train_samples_per_epoch.to_string(),
                f(r.report.train_overall.median_px),
                f(r.report.overall.all.median_px),
                f(r.report.train_overall.median_deg),
                f(r.report.overall.all.median_deg),
            ]);
        }
        let _ = writeln!(md, "## In-plane samples per view (figure 7.1)\n\nThe thesis: with 24 and 36 the validation loss stays well above the training loss; 60 closes the gap (no numbers printed).\n");
        if !left_out.is_empty() {
            let _ = writeln!(md, "The dataset holds {held} in-plane samples per view, so K = {} would train on the whole set, the last row's run, and are left out; a set made with `kreisel train synth … --pose-per-view 60` has every row.\n", left_out.join(", "));
        }
        table(
            &mut md,
            &[
                "per view",
                "train samples",
                "train px",
                "val px",
                "train deg",
                "val deg",
            ],
            &rows,
        );
    }

    if wants("scaling") {
        let s_px = f64::from(config.input_px);
        // The same balance as β = 0.5 on [-1, 1]: a pixel of the crop is 2 / S of the unit.
        let beta = 1.0 / (1.0 + (s_px / 2.0).powi(2));
        let unscaled = PoseTrainConfig {
            xy: XyScaling::Pixels,
            loss: LossForm::Weighted,
            beta,
            ..base.clone()
        };
        let s = run("multi_occluded", &base, None)?;
        let u = run("multi_unscaled", &unscaled, None)?;
        let _ = writeln!(md, "## Output scaling (table 7.5)\n\nScaled: `x, y` in [-1, 1], β = 0.5; unscaled: pixels of the {} px crop, β = {beta:.2e} (the same balance).\n", config.input_px);
        table(
            &mut md,
            &[
                "",
                "train px",
                "val px",
                "train deg",
                "val deg",
                "thesis train px",
                "thesis val px",
                "thesis train deg",
                "thesis val deg",
            ],
            &[
                vec![
                    "scaled".into(),
                    f(s.report.train_overall.median_px),
                    f(s.report.overall.all.median_px),
                    f(s.report.train_overall.median_deg),
                    f(s.report.overall.all.median_deg),
                    "4.6".into(),
                    "6.8".into(),
                    "3.2".into(),
                    "8.2".into(),
                ],
                vec![
                    "unscaled".into(),
                    f(u.report.train_overall.median_px),
                    f(u.report.overall.all.median_px),
                    f(u.report.train_overall.median_deg),
                    f(u.report.overall.all.median_deg),
                    "3.24".into(),
                    "6.6".into(),
                    "2.9".into(),
                    "6.9".into(),
                ],
            ],
        );
    }

    if wants("unseen") {
        let drills: Vec<&String> = names.iter().filter(|n| n.starts_with("drill")).collect();
        if drills.len() < 2 {
            let _ = writeln!(md, "## Unseen drill (table 7.6)\n\nNot run: the dataset has {} drill classes (`drill*`), the experiment needs two or more.\n", drills.len());
        } else {
            let held = drills[drills.len() - 1].clone();
            let c = PoseTrainConfig {
                blocks: PoseBlocks::Single,
                unseen: vec![held.clone()],
                ..base.clone()
            };
            let r = run("single_unseen_drill", &c, None)?;
            let fig = r.report.per_class.get(&held).cloned().unwrap_or_default();
            let _ = writeln!(md, "## A drill never seen in training (table 7.6)\n\nSingle block trained on every class but `{held}`, tested on `{held}`'s validation samples.\n");
            table(
                &mut md,
                &[
                    "",
                    "without occlusion",
                    "with occlusion",
                    "thesis without",
                    "thesis with",
                ],
                &[
                    vec![
                        "translation [px]".into(),
                        f(fig.unoccluded.median_px),
                        f(fig.occluded.median_px),
                        "36.34".into(),
                        "39.52".into(),
                    ],
                    vec![
                        "quaternion [norm ·10⁻²]".into(),
                        f100(fig.unoccluded.median_quat_norm),
                        f100(fig.occluded.median_quat_norm),
                        "0.362 (as printed)".into(),
                        "0.397 (as printed)".into(),
                    ],
                    vec![
                        "angle [deg]".into(),
                        f(fig.unoccluded.median_deg),
                        f(fig.occluded.median_deg),
                        "33.6".into(),
                        "38.21".into(),
                    ],
                ],
            );
        }
    }

    if wants("invariance") {
        let variant = PoseTrainConfig {
            canonical: false,
            ..base.clone()
        };
        let inv = run("multi_occluded", &base, None)?;
        let var = run("multi_variant_targets", &variant, None)?;
        let symmetric: Vec<&String> = names
            .iter()
            .enumerate()
            .filter(|(i, _)| !prepared.set.objects[*i].symmetry.is_none())
            .map(|(_, n)| n)
            .collect();
        let _ = writeln!(md, "## Invariant ground truth (table 7.7)\n\nRotation targets canonical over the symmetry (invariant) against the true rotations (variant); both scored up to the symmetry. Symmetric classes: {symmetric:?}. The thesis (hand weight): variant 2.67 / 2.67 px, 1.67 / 1.72° (train / val); invariant 1.44 / 1.52 px, 0.74 / 0.80°.\n");
        let mut rows = Vec::new();
        for n in names.iter() {
            let g = |r: &Run| {
                (
                    r.report.train_per_class.get(n).and_then(|x| x.median_px),
                    r.report.per_class.get(n).and_then(|x| x.all.median_px),
                    r.report.train_per_class.get(n).and_then(|x| x.median_deg),
                    r.report.per_class.get(n).and_then(|x| x.all.median_deg),
                )
            };
            let (a, b) = (g(&var), g(&inv));
            rows.push(vec![
                if symmetric.contains(&n) {
                    format!("**{n}**")
                } else {
                    n.clone()
                },
                f(a.0),
                f(a.1),
                f(a.2),
                f(a.3),
                f(b.0),
                f(b.1),
                f(b.2),
                f(b.3),
            ]);
        }
        table(
            &mut md,
            &[
                "object",
                "variant train px",
                "variant val px",
                "variant train deg",
                "variant val deg",
                "invariant train px",
                "invariant val px",
                "invariant train deg",
                "invariant val deg",
            ],
            &rows,
        );
    }

    if wants("retain") && names.len() >= 2 {
        let new = names[names.len() - 1].clone();
        let old: Vec<String> = names[..names.len() - 1].to_vec();
        let mut curves: Vec<(String, Points, Points)> = Vec::new();
        let mut rows = Vec::new();
        let mut copied_from: Option<super::pose::BlockCopy> = None;
        for blocks in [PoseBlocks::Multi, PoseBlocks::Single] {
            let tag = if blocks == PoseBlocks::Multi {
                "multi"
            } else {
                "single"
            };
            let initial = PoseTrainConfig {
                blocks,
                unseen: vec![new.clone()],
                ..base.clone()
            };
            let first = run(&format!("{tag}_without_{new}"), &initial, None)?;
            let all = PoseTrainConfig {
                blocks,
                ..base.clone()
            };
            let without = out
                .join("runs")
                .join(format!("{tag}_without_{new}.safetensors"));
            let mut variants = Vec::new();
            if blocks == PoseBlocks::Multi {
                // Copy: the new object's (never trained) block takes the old blocks' mean …
                let device = burn::tensor::Device::flex();
                let mut head = super::checkpoint::ids_from_paths(crate::nets::pose::PoseHead::new(
                    &first.report.net.head,
                    &device,
                ));
                super::checkpoint::load_weights(&mut head, &without)?;
                let n_old = names.len() - 1;
                let mean = head.copy_block(n_old, &(0..n_old).collect::<Vec<_>>())?;
                // … or the old block that fits the new object's samples best, if one beats the
                // mean (`nearest_block`: the thesis copied its other drill's block), as
                // `kreisel train pose --from` does.
                let candidates: Vec<usize> = (0..=n_old).collect();
                let (best, copy) = super::pose::nearest_block(
                    &mean,
                    &prepared,
                    &all,
                    names.len() as u8,
                    &candidates,
                    &device,
                )?;
                progress.note(&format!(
                    "{new}'s block copied from {} (losses {:?})",
                    copy.from, copy.losses
                ));
                let mean_path = out
                    .join("runs")
                    .join(format!("{tag}_mean_{new}.safetensors"));
                save_weights(&mean, &mean_path)?;
                if let Some(b) = best {
                    let nearest = mean.copy_block(n_old, &[b])?;
                    let path = out
                        .join("runs")
                        .join(format!("{tag}_copied_{new}.safetensors"));
                    save_weights(&nearest, &path)?;
                    variants.push((
                        format!("multi retained + copied from {}", copy.from),
                        run(&format!("{tag}_retained_{new}"), &all, Some(&path))?,
                    ));
                }
                copied_from = Some(copy);
                variants.push((
                    "multi retained + mean of the old blocks".to_string(),
                    run(
                        &format!("{tag}_retained_mean_{new}"),
                        &all,
                        Some(&mean_path),
                    )?,
                ));
                variants.push((
                    "multi from scratch".to_string(),
                    run("multi_occluded", &all, None)?,
                ));
            } else {
                variants.push((
                    "single retained".to_string(),
                    run(&format!("{tag}_retained_{new}"), &all, Some(&without))?,
                ));
            }
            for (label, r) in variants {
                let px: Vec<(f64, f64)> = r
                    .report
                    .curve
                    .iter()
                    .filter_map(|p| {
                        p.val_per_class
                            .get(&new)
                            .and_then(|v| v[0])
                            .map(|v| (p.epoch, v))
                    })
                    .collect();
                let deg: Vec<(f64, f64)> = r
                    .report
                    .curve
                    .iter()
                    .filter_map(|p| {
                        p.val_per_class
                            .get(&new)
                            .and_then(|v| v[1])
                            .map(|v| (p.epoch, v))
                    })
                    .collect();
                let (_, old_fig) = per_class(
                    &r.errors
                        .iter()
                        .copied()
                        .filter(|e| usize::from(e.class_id) < names.len())
                        .collect::<Vec<_>>(),
                    &classes,
                    figures,
                );
                rows.push(vec![
                    label.clone(),
                    f(px.first().map(|p| p.1)),
                    f(deg.first().map(|p| p.1)),
                    f(px.last().map(|p| p.1)),
                    f(deg.last().map(|p| p.1)),
                    f(old_fig.median_px),
                    f(old_fig.median_deg),
                ]);
                curves.push((label, px, deg));
            }
        }
        // "Fewer epochs" (the thesis): the first epoch each run is at least as good as the run
        // from scratch at its end, in pixels and in degrees.
        let scratch_end = curves
            .iter()
            .find(|(l, _, _)| l == "multi from scratch")
            .and_then(|(_, px, deg)| Some((px.last()?.1, deg.last()?.1)));
        for (row, (_, px, deg)) in rows.iter_mut().zip(&curves) {
            let at = scratch_end.and_then(|(end_px, end_deg)| {
                px.iter()
                    .zip(deg)
                    .find(|(p, d)| p.1 <= end_px && d.1 <= end_deg)
                    .map(|(p, _)| p.0)
            });
            row.insert(5, f(at));
        }
        let copied = match &copied_from {
            Some(c) => format!(
                "multi block: the new block copied from the old blocks' mean, and from the candidate whose outputs fit `{new}`'s training samples best, **{}** (mean loss per sample: {})",
                c.from,
                c.losses
                    .iter()
                    .map(|(k, v)| format!("{k} {v:.4}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            None => "multi block: the new block copied from the old blocks' mean".to_string(),
        };
        let _ = writeln!(md, "## Adding an object: retained / copied weights against scratch (figures 7.22–7.26)\n\nFirst trained without `{new}` ({} other classes), then on all classes for {} epochs: retaining the weights ({copied}) against a multi-block net from scratch. Errors of `{new}`; curves: `retain.png`. The thesis (which copied the block of the drill it had to a new drill): retained weights reach the accuracy in fewer epochs.\n", old.len(), config.epochs);
        table(
            &mut md,
            &[
                "run",
                "new px at start",
                "new deg at start",
                "new px at end",
                "new deg at end",
                "epochs to the scratch run's end (px and °)",
                "all classes px at end",
                "all classes deg at end",
            ],
            &rows,
        );
        let colours = [[30, 90, 200], [200, 40, 40], [30, 160, 60]];
        let pick = |px: bool| -> Vec<Curve> {
            curves
                .iter()
                .zip(colours)
                .map(|((n, p, d), c)| (n.clone(), c, if px { p.clone() } else { d.clone() }))
                .collect()
        };
        write_png_atomic(
            &out.join("retain.png"),
            &curves_png(&[
                ("new object: median centre error [px]", "epoch", pick(true)),
                (
                    "new object: median rotation error [deg]",
                    "epoch",
                    pick(false),
                ),
            ]),
        )?;
    }
    let _ = writeln!(
        md,
        "Wall time of all runs: {:.0} s.",
        started.elapsed().as_secs_f64()
    );
    write_atomic(&report_path, md.as_bytes())?;
    Ok(format!(
        "{} pose runs in {:.0} s",
        runs_count(out),
        started.elapsed().as_secs_f64()
    ))
}

/// `(x, y)` points of a curve.
type Points = Vec<(f64, f64)>;

/// A curve: name, colour, points.
type Curve = (String, [u8; 3], Points);

/// A panel: title, x label, curves.
type PanelSpec<'a> = (&'a str, &'a str, Vec<Curve>);

fn curves_png(panels: &[PanelSpec]) -> image::RgbImage {
    let panels: Vec<Panel> = panels
        .iter()
        .map(|(title, x_label, series)| Panel {
            title,
            x_label,
            y_range: None,
            series: series
                .iter()
                .map(|(name, colour, points)| Series {
                    name,
                    colour: *colour,
                    points,
                })
                .collect(),
        })
        .collect();
    render(&panels)
}

fn runs_count(out: &Path) -> usize {
    std::fs::read_dir(out.join("runs"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                .count()
        })
        .unwrap_or(0)
}
