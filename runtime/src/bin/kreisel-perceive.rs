//! `kreisel-perceive`: the robot's perception over image files and capture folders.
//!
//! ```text
//! kreisel-perceive image --models NETS_DIR --rgb RGB.png --depth DEPTH.png --camera CAMERA.json --out DIR [--present NAME,...] [--icp]
//! kreisel-perceive capture --models NETS_DIR CAPTURE_DIR --out DIR [--present NAME,...]
//! kreisel-perceive bench --models NETS_DIR [--frames N] [--rgb … --depth … --camera …]
//! kreisel-perceive live --models NETS_DIR --camera realsense:auto --out DIR [--frames N]
//! ```
//!
//! Per frame it writes (atomically):
//!
//! - `detections.json`: [`Detections`] — `width`, `height`, `classes`, `present`, and per
//!   instance `class`, `class_id`, `pixels`, `box` (`[x_min, y_min, x_max, y_max]`, inclusive),
//!   `centroid_px`, `touches_border`, `depth_m` (median observed depth), `depth_coverage`,
//!   `score` (confidence in [0, 1]: the net's mean softmax probability of the class over the
//!   instance's pixels; drawn as a percentage on the overlay),
//!   `position_m` (the centroid's 3D point, camera frame), `pose_status` and `pose_reason`, and
//!   when posed `camera_from_object` (4 × 4 row-major, metres; the model frame's origin is the
//!   capture turntable's centre) and `centre_m` (the object's centre, camera frame), and with
//!   `--icp` its `refinement` (the net's pose before ICP, the fit: `rms_mm`,
//!   `inlier_fraction`, `free_space_fraction`) or, where ICP found no fit, `refinement_failure`
//!   (why, in words: the pose is then the net's alone and seldom to be trusted) and, where instances that ICP put on the same
//!   object were joined into this one, `joined_parts` (their number), and with `--icp`
//!   `completed_pixels` (pixels its refined pose added, `kreisel_runtime::complete`);
//!   `snapped_pixels` (pixels whose label the depth edges changed, `kreisel_runtime::snap`;
//!   their time is part of `times.instances_ms`); `warnings`; `times` (ms per stage);
//! - `labels.png`: 8-bit class ids at the frame's size (0 = background);
//! - `overlay.png`: the frame with the instances tinted, boxed and named.
//!
//! `capture` writes those per stop under `DIR/seq_SS/stop_MMM/` and `DIR/perceive.json` (frames,
//! instances per class, mean stage times); rerunning it skips stops already done.
//! `live` streams from an RGB-D camera through `kreisel-hal` (build with `--features
//! realsense`) and rewrites the three files in `DIR` for every frame, so a viewer always finds
//! the latest; `--frames 0` (the default) runs until interrupted.
//! `CAMERA.json` is described in `kreisel_runtime::input`.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use kreisel_hal::capture::CaptureFolder;
use kreisel_hal::frame::RgbdFrame;
use kreisel_hal::fsutil::{write_json_atomic, write_png_atomic};
use kreisel_runtime::input::{capture_frame, read_frame, CameraFile};
use kreisel_runtime::overlay::overlay;
use kreisel_runtime::perception::InstanceFlags;
use kreisel_runtime::refine::RefineOptions;
use kreisel_runtime::{Detections, Perception, RunOptions, StageTimes};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "kreisel-perceive",
    version,
    about = "Masks and poses from RGB-D frames (tract)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args)]
struct Nets {
    /// Folder with `seg.onnx` (and `pose.onnx` when trained).
    #[arg(long)]
    models: PathBuf,
    /// Informed segmentation: the classes known to be in the scene, comma-separated.
    #[arg(long, value_delimiter = ',')]
    present: Option<Vec<String>>,
    /// Components smaller than this many pixels are not instances.
    #[arg(long)]
    min_pixels: Option<u64>,
    #[command(flatten)]
    instances: InstanceFlags,
    /// Pose only these classes, comma-separated (default: every class the pose net knows).
    #[arg(long, value_delimiter = ',')]
    pose: Option<Vec<String>>,
    /// Pose at most this many instances per frame, the largest first.
    #[arg(long)]
    max_poses: Option<usize>,
    /// Refine each pose by ICP of the model points (carried by `pose.onnx`) against the depth.
    #[arg(long)]
    icp: bool,
    /// With `--icp`: also start from this many rotations spread over SO(3) (a global search:
    /// the net's rotation is no start for objects heaped in a bin; 0: the net's pose only).
    #[arg(long, default_value_t = kreisel_runtime::refine::DEFAULT_HYPOTHESES)]
    icp_hypotheses: usize,
    /// With `--icp`: keep instances apart that ICP put on the same object.
    #[arg(long)]
    icp_no_join: bool,
    /// With `--icp`: keep the net's masks as they are (no completion from the refined poses).
    #[arg(long)]
    icp_no_complete: bool,
}

#[derive(Args)]
struct FrameFiles {
    /// Colour image (8-bit PNG or JPEG).
    #[arg(long)]
    rgb: PathBuf,
    /// Depth registered to colour (16-bit PNG, units of the camera file's `depth_scale_m`).
    #[arg(long)]
    depth: PathBuf,
    /// `fx fy cx cy width height depth_scale_m` as JSON.
    #[arg(long)]
    camera: PathBuf,
}

#[derive(Subcommand)]
enum Command {
    /// One frame from image files.
    Image {
        #[command(flatten)]
        nets: Nets,
        #[command(flatten)]
        files: FrameFiles,
        #[arg(long)]
        out: PathBuf,
    },
    /// Every stop of a capture folder.
    Capture {
        #[command(flatten)]
        nets: Nets,
        capture: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// A live RGB-D camera (`realsense:auto`, `realsense:<serial>`).
    Live {
        #[command(flatten)]
        nets: Nets,
        /// The camera's device URI.
        #[arg(long)]
        camera: String,
        #[arg(long)]
        out: PathBuf,
        /// Frames to process (0: until interrupted).
        #[arg(long, default_value_t = 0)]
        frames: u64,
    },
    /// Latency of each stage over repeated frames.
    Bench {
        #[command(flatten)]
        nets: Nets,
        /// Frames to time (after 5 warm-up frames).
        #[arg(long, default_value_t = 50)]
        frames: usize,
        #[arg(long)]
        rgb: Option<PathBuf>,
        #[arg(long)]
        depth: Option<PathBuf>,
        #[arg(long)]
        camera: Option<PathBuf>,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also measure the throughput of this many pipelines in parallel, each on its own
        /// thread with its own tract state (frames alternate between them).
        #[arg(long, default_value_t = 2)]
        workers: usize,
    },
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn open(nets: &Nets) -> Result<(Perception, RunOptions)> {
    let p = Perception::load(&nets.models)?;
    let present = match &nets.present {
        Some(names) => Some(p.class_ids(names)?),
        None => None,
    };
    let pose_classes = match &nets.pose {
        Some(names) => Some(p.class_ids(names)?),
        None => None,
    };
    let options = RunOptions {
        present,
        min_pixels: nets.min_pixels,
        depth_jump_m: nets.instances.depth_jump_m().map_err(anyhow::Error::msg)?,
        fragment_pixels: nets.instances.fragment_pixels,
        edge_band_px: nets.instances.edge_band_px,
        bilinear_labels: nets.instances.bilinear_labels,
        pose_classes,
        max_poses: nets.max_poses,
        refine: nets.icp.then(|| RefineOptions {
            hypotheses: nets.icp_hypotheses,
            join_same_object: !nets.icp_no_join,
            complete_masks: !nets.icp_no_complete,
            ..RefineOptions::default()
        }),
    };
    Ok((p, options))
}

/// Runs one frame and writes its three files into `out`.
fn perceive_into(
    p: &mut Perception,
    options: &RunOptions,
    frame: &RgbdFrame,
    out: &Path,
) -> Result<Detections> {
    let d = p.run(frame, options)?;
    std::fs::create_dir_all(out).with_context(|| format!("create `{}`", out.display()))?;
    if let Some(labels) = p.labels() {
        write_png_atomic(&out.join("labels.png"), labels)?;
    }
    write_png_atomic(
        &out.join("overlay.png"),
        &overlay(&frame.colour, p.instance_map(), &d, Some(&frame.intrinsics)),
    )?;
    write_json_atomic(&out.join("detections.json"), &d)?;
    Ok(d)
}

fn print_detections(d: &Detections) {
    for w in &d.warnings {
        eprintln!("warning: {w}");
    }
    for i in &d.instances {
        let depth = i
            .depth_m
            .map_or("no depth".to_string(), |z| format!("{z:.3} m"));
        println!(
            "  {:<14} {:>7} px  box {:?}  {depth}  {}",
            i.class,
            i.pixels,
            i.bbox,
            serde_json::to_string(&i.pose_status).unwrap_or_default()
        );
    }
    println!(
        "  {} instances in {:.1} ms (segmentation {:.1} ms)",
        d.instances.len(),
        d.times.total_ms,
        d.times.segmentation_ms
    );
}

#[derive(Serialize)]
struct CaptureReport {
    capture: String,
    frames: usize,
    skipped_done: usize,
    instances_per_class: BTreeMap<String, usize>,
    mean_times: StageTimes,
}

#[derive(Serialize)]
struct StageStats {
    mean_ms: f64,
    median_ms: f64,
    p95_ms: f64,
}

fn stats(mut v: Vec<f64>) -> StageStats {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| {
        v.get(((v.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(0.0)
    };
    StageStats {
        mean_ms: v.iter().sum::<f64>() / v.len().max(1) as f64,
        median_ms: at(0.5),
        p95_ms: at(0.95),
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Image { nets, files, out } => {
            let (mut p, options) = open(&nets)?;
            let camera = CameraFile::read(&files.camera)?;
            let frame = read_frame(&files.rgb, &files.depth, &camera)?;
            let d = perceive_into(&mut p, &options, &frame, &out)?;
            print_detections(&d);
            println!(
                "wrote {}/detections.json, labels.png, overlay.png",
                out.display()
            );
        }
        Command::Capture { nets, capture, out } => {
            let (mut p, options) = open(&nets)?;
            let folder = CaptureFolder::open(&capture)?;
            let stops = folder.frames()?;
            if stops.is_empty() {
                bail!("capture `{}` has no captured stops", capture.display());
            }
            let mut times = Vec::new();
            let mut per_class = BTreeMap::new();
            let mut skipped = 0;
            for (k, stop) in stops.iter().enumerate() {
                let rel = stop.dir.strip_prefix(&folder.root).unwrap_or(&stop.dir);
                let dir = out.join(rel);
                if dir.join("detections.json").is_file() {
                    skipped += 1;
                    continue;
                }
                let frame = capture_frame(&folder, stop)?;
                let d = perceive_into(&mut p, &options, &frame, &dir)
                    .with_context(|| format!("stop `{}`", stop.dir.display()))?;
                for i in &d.instances {
                    *per_class.entry(i.class.clone()).or_insert(0) += 1;
                }
                println!(
                    "[{}/{}] {}: {} instances, {:.1} ms",
                    k + 1,
                    stops.len(),
                    rel.display(),
                    d.instances.len(),
                    d.times.total_ms
                );
                times.push(d.times);
            }
            let report = CaptureReport {
                capture: capture.display().to_string(),
                frames: stops.len(),
                skipped_done: skipped,
                instances_per_class: per_class,
                mean_times: StageTimes::mean(&times),
            };
            write_json_atomic(&out.join("perceive.json"), &report)?;
            println!(
                "{} stops ({} already done), mean {:.1} ms per frame; wrote {}/perceive.json",
                stops.len(),
                skipped,
                report.mean_times.total_ms,
                out.display()
            );
        }
        Command::Live {
            nets,
            camera,
            out,
            frames,
        } => {
            let (mut p, options) = open(&nets)?;
            let mut cam = kreisel_hal::uri::open_rgbd_camera(&camera)
                .with_context(|| format!("--camera `{camera}`"))?;
            cam.start().with_context(|| format!("start `{camera}`"))?;
            let mut done = 0u64;
            while frames == 0 || done < frames {
                let frame = cam
                    .wait_frame(std::time::Duration::from_secs(2))
                    .with_context(|| format!("frame from `{camera}`"))?;
                let d = perceive_into(&mut p, &options, &frame, &out)?;
                done += 1;
                println!(
                    "frame {}: {} instances, {:.1} ms",
                    frame.frame_number,
                    d.instances.len(),
                    d.times.total_ms
                );
            }
            cam.stop()?;
        }
        Command::Bench {
            nets,
            frames,
            rgb,
            depth,
            camera,
            json,
            workers,
        } => {
            let (mut p, options) = open(&nets)?;
            let frame = match (rgb, depth, camera) {
                (Some(r), Some(d), Some(c)) => read_frame(&r, &d, &CameraFile::read(&c)?)?,
                (None, None, None) => kreisel_runtime::input::pattern_frame(),
                _ => bail!("--rgb, --depth and --camera go together"),
            };
            for _ in 0..5 {
                p.run(&frame, &options)?;
            }
            let mut all = Vec::with_capacity(frames);
            let mut instances = 0;
            for _ in 0..frames.max(1) {
                let d = p.run(&frame, &options)?;
                instances = d.instances.len();
                all.push(d.times);
            }
            let pick = |f: fn(&StageTimes) -> f64| stats(all.iter().map(f).collect());
            let mut table = BTreeMap::new();
            table.insert("resize", pick(|t| t.resize_ms));
            table.insert("segmentation", pick(|t| t.segmentation_ms));
            table.insert("labels", pick(|t| t.labels_ms));
            table.insert("instances", pick(|t| t.instances_ms));
            table.insert("pose", pick(|t| t.pose_ms));
            table.insert("total", pick(|t| t.total_ms));
            println!(
                "{}×{} frame, net input {}×{}, {} classes, {} instances, {} frames:",
                frame.colour.width(),
                frame.colour.height(),
                p.seg().metadata().input.width,
                p.seg().metadata().input.height,
                p.classes().len(),
                instances,
                all.len()
            );
            println!(
                "  {:<14} {:>9} {:>9} {:>9}",
                "stage", "mean ms", "median", "p95"
            );
            for (name, s) in &table {
                println!(
                    "  {name:<14} {:>9.2} {:>9.2} {:>9.2}",
                    s.mean_ms, s.median_ms, s.p95_ms
                );
            }
            let throughput = kreisel_runtime::perception::throughput(
                p.seg(),
                &options,
                &frame,
                workers.max(1),
                frames.max(1),
            )?;
            println!(
                "  throughput with {} parallel pipelines: {throughput:.1} frames/s",
                workers.max(1)
            );
            let rss = peak_rss_kib();
            let exe = std::env::current_exe()
                .ok()
                .and_then(|e| std::fs::metadata(e).ok())
                .map(|m| m.len());
            println!(
                "  peak RSS {} KiB, binary {} bytes",
                rss.map_or("?".into(), |v| v.to_string()),
                exe.map_or("?".into(), |v| v.to_string())
            );
            if let Some(path) = json {
                let value = serde_json::json!({
                    "frame": [frame.colour.width(), frame.colour.height()],
                    "input": [p.seg().metadata().input.width, p.seg().metadata().input.height],
                    "frames": all.len(),
                    "instances": instances,
                    "stages": table,
                    "workers": workers.max(1),
                    "throughput_fps": throughput,
                    "peak_rss_kib": rss,
                    "binary_bytes": exe,
                });
                write_json_atomic(&path, &value)?;
            }
        }
    }
    Ok(())
}

/// Peak resident memory of this process (Linux `VmHWM`).
fn peak_rss_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}
