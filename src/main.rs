//! `kreisel`: the workstation command line. Thin: it parses arguments, calls the crates and
//! prints. Nothing a test needs lives here.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use kreisel_capture::calibration::rotation::{
    board_from_layout, calibrate_frames, capture_rotation, rotation_from_capture,
    write_calibration, RotationConfig,
};
use kreisel_capture::calibration::AxisCheckConfig;
use kreisel_capture::session::{run_capture, CalibrationSource, CaptureConfig, Progress};
use kreisel_hal::board::BoardLayout;
use kreisel_hal::capture::CaptureFolder;
use kreisel_hal::clock::{Clock, SystemClock};
use kreisel_hal::device::{self, Turntable};
use kreisel_hal::rig::{Operator, Rig};
use kreisel_sim::rig::{SimRig, SimRigConfig};
use std::io::{BufRead, IsTerminal, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "kreisel",
    version,
    about = "Teach a robot a new object: capture, train, perceive"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The capture rig: cameras, turntable, capture sessions.
    #[command(subcommand)]
    Rig(RigCommand),
    /// The offline trainer: object models, (later) synthetic data and networks.
    #[command(subcommand)]
    Train(TrainCommand),
}

#[derive(Subcommand)]
enum TrainCommand {
    /// Build the object model of a capture: masks, alignment of the sequences, cut-outs,
    /// point cloud; `DIR/report.json` says how good it is.
    Model(ModelArgs),
    /// Synthetic training data from object models: segmentation scenes, pose samples (a BOP
    /// dataset), contact sheets; `DIR/summary.json` counts them per class and split.
    Synth(SynthArgs),
}

#[derive(Args)]
struct SynthArgs {
    /// Object model folders (from `kreisel train model`), one class each, ids 1.. in this order.
    #[arg(required = true)]
    models: Vec<PathBuf>,
    /// Where the dataset goes.
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random choice: the same seed writes the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Segmentation scenes in all (train + validation).
    #[arg(long, default_value_t = 1000)]
    seg_scenes: u32,
    /// In-plane rotations per captured view for the pose set (the thesis's K: 24, 36, 60).
    #[arg(long, default_value_t = 60)]
    pose_per_view: u32,
    /// Side of the segmentation scenes, pixels.
    #[arg(long, default_value_t = 320)]
    size: u32,
    /// Side of the pose crops, pixels.
    #[arg(long, default_value_t = 320)]
    pose_size: u32,
    /// Share of each class's captured views held out for validation.
    #[arg(long, default_value_t = 0.2)]
    val_fraction: f64,
    /// Simulated bin scenes rendered as annotated backgrounds.
    #[arg(long, default_value_t = 12)]
    bin_backgrounds: usize,
    /// A folder of extra background photos (PNG/JPEG; may repeat). A photo NAME.png with a
    /// label map NAME.labels.png beside it (8-bit, values named in the folder's labels.json,
    /// e.g. {"1": "drill_1"}) is an annotated scene: its class objects keep their labels.
    #[arg(long)]
    backgrounds: Vec<PathBuf>,
    /// Leave out the built-in CC0 photos.
    #[arg(long)]
    no_built_in_photos: bool,
    /// Chance that a pose sample gets a synthetic occluder.
    #[arg(long, default_value_t = 0.5)]
    occlusion: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Replace a dataset already in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args)]
struct ModelArgs {
    /// The capture folder (from `kreisel rig capture`).
    capture: PathBuf,
    /// Where the object model goes.
    #[arg(long)]
    out: PathBuf,
    /// Mask settings (JSON; see trainer/src/mask/settings.rs); default: automatic.
    #[arg(long)]
    mask_settings: Option<PathBuf>,
    /// The operator's SR300 threshold (instead of the automatic one).
    #[arg(long)]
    threshold: Option<f32>,
    /// Object shape for the masks: holes (keep holes), convex (convex hull), fill.
    #[arg(long)]
    shape: Option<String>,
    /// The operator's transforms between sequences (JSON: {"seq0_from_seq": {"1": pose}}),
    /// which win over the automatic alignment.
    #[arg(long)]
    alignment: Option<PathBuf>,
}

#[derive(Subcommand)]
enum RigCommand {
    /// Capture an object: background frame, then sequences × turntable stops.
    Capture(CaptureArgs),
    /// Calibrate the rig from the AprilTag board on the turntable (one full turn).
    Calibrate(CalibrateArgs),
    /// Render one simulated frame (colour, depth, mask PNGs) for a person to look at.
    Render(RenderArgs),
    /// Drive the turntable.
    Turntable(TurntableArgs),
    /// List the devices this build can open.
    Devices(DevicesArgs),
}

#[derive(Args, Clone)]
struct SimArgs {
    /// Use the simulated rig (SR300, D3400 and turntable firmware on a pseudo-terminal).
    #[arg(long)]
    sim: bool,
    /// Object on the simulated turntable: a procedural name, an object file (.toml) or an OBJ.
    #[arg(long, default_value = "epsom_salts")]
    object: String,
    /// Seed of the simulated rig.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Width of the simulated DSLR stills (the 6000×4000 sensor is rendered smaller).
    #[arg(long, default_value_t = 1200)]
    still_width: u32,
    /// Run the simulated clock at this multiple of real time (default: as fast as possible).
    #[arg(long)]
    sim_speed: Option<f64>,
}

impl SimArgs {
    fn rig(&self) -> Result<SimRig> {
        let mut config = SimRigConfig {
            seed: self.seed,
            object: self.object.clone(),
            clock_speed: self.sim_speed,
            ..SimRigConfig::default()
        };
        if !(64..=6000).contains(&self.still_width) {
            bail!("--still-width {} is not in 64..=6000", self.still_width);
        }
        config.d3400.width = self.still_width;
        SimRig::new(config).context("starting the simulated rig")
    }
}

#[derive(Args)]
struct CaptureArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Placements of the object (a different face up each).
    #[arg(long, default_value_t = 2)]
    sequences: u32,
    /// Turntable stops per placement.
    #[arg(long, default_value_t = 20)]
    stops: u32,
    /// The capture folder.
    #[arg(long)]
    out: PathBuf,
    /// Overwrite an existing capture in --out.
    #[arg(long)]
    force: bool,
    /// Pairs further apart than this are discarded, milliseconds.
    #[arg(long, default_value_t = 20.0)]
    max_dt_ms: f64,
    /// Wait after each turntable move, milliseconds.
    #[arg(long, default_value_t = 300)]
    settle_ms: u64,
    #[command(flatten)]
    devices: RealRigArgs,
    /// Calibration the poses come from (from `kreisel rig calibrate`). Without it, a simulated
    /// capture calibrates the rig first with one turn of the empty turntable.
    #[arg(long)]
    calibration: Option<PathBuf>,
    #[command(flatten)]
    turn: TurnArgs,
}

/// The devices of a real rig (ignored with --sim).
#[derive(Args, Clone)]
struct RealRigArgs {
    /// RGB-D camera of a real rig.
    #[arg(long, default_value = "realsense:auto")]
    rgbd: String,
    /// Still camera of a real rig.
    #[arg(long, default_value = "gphoto2:auto")]
    still: String,
    /// Turntable of a real rig.
    #[arg(long, default_value = "serial:/dev/ttyUSB0")]
    turntable: String,
}

impl RealRigArgs {
    fn open(&self) -> Result<Rig> {
        Ok(Rig {
            rgbd: device::open_rgbd_camera(&self.rgbd)?,
            still: device::open_still_camera(&self.still)?,
            turntable: device::open_turntable(&self.turntable)?,
            clock: Arc::new(SystemClock::new()),
            depth_scale_m: 1.0 / 8000.0,
            truth: None,
        })
    }
}

#[derive(Args, Clone)]
struct TurnArgs {
    /// Tag board file (JSON, tag ids, sizes and positions); default: the rig's nine-tag ring.
    #[arg(long)]
    board: Option<PathBuf>,
    /// Turntable stops of a calibration turn.
    #[arg(long, default_value_t = 24)]
    calibration_stops: u32,
}

impl TurnArgs {
    fn board(&self) -> Result<BoardLayout> {
        match &self.board {
            Some(p) => Ok(BoardLayout::load(p)?),
            None => Ok(BoardLayout::default()),
        }
    }
    fn rotation(&self, settle_ms: u64, max_dt_ms: f64) -> Result<RotationConfig> {
        Ok(RotationConfig {
            stops: self.calibration_stops,
            settle: Duration::from_millis(settle_ms),
            max_dt: duration_ms(max_dt_ms, "--max-dt-ms")?,
        })
    }
}

fn duration_ms(ms: f64, flag: &str) -> Result<Duration> {
    Duration::try_from_secs_f64(ms / 1e3)
        .map_err(|_| anyhow::anyhow!("{flag} {ms} is not a duration"))
}

#[derive(Args)]
struct CalibrateArgs {
    #[command(flatten)]
    sim: SimArgs,
    #[command(flatten)]
    turn: TurnArgs,
    /// Calibrate from the stops of a capture folder instead of turning the turntable now.
    #[arg(long)]
    from: Option<PathBuf>,
    /// Where calibration.json and the plots go.
    #[arg(long)]
    out: PathBuf,
    /// Wait after each turntable move, milliseconds.
    #[arg(long, default_value_t = 300)]
    settle_ms: u64,
    /// RGB-D frame and still further apart than this are not paired, milliseconds.
    #[arg(long, default_value_t = 20.0)]
    max_dt_ms: f64,
    #[command(flatten)]
    devices: RealRigArgs,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    sim: SimArgs,
    /// Output folder for the PNGs.
    #[arg(long)]
    out: PathBuf,
    /// Turntable angle, degrees.
    #[arg(long, default_value_t = 0.0)]
    angle_deg: f64,
    /// Placement (sequence) of the object.
    #[arg(long, default_value_t = 0)]
    sequence: u32,
    /// Also render a bin scene: a tote holding this many of the procedural objects (seeded).
    #[arg(long)]
    bin: Option<usize>,
}

#[derive(Args)]
struct TurntableArgs {
    #[command(subcommand)]
    action: TurntableAction,
    /// The turntable (`serial:/dev/ttyUSB0`), or `sim:turntable` for the simulated one.
    #[arg(long, global = true, default_value = "serial:/dev/ttyUSB0")]
    device: String,
}

#[derive(Subcommand)]
enum TurntableAction {
    /// Find the home position.
    Home,
    /// Turn to an absolute angle.
    Goto {
        /// Degrees.
        angle_deg: f64,
    },
    /// Print where it is and what it does.
    Status,
}

#[derive(Args)]
struct DevicesArgs {
    /// Also list the simulated devices.
    #[arg(long)]
    sim: bool,
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("KREISEL_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Rig(RigCommand::Capture(a)) => capture(a),
        Command::Rig(RigCommand::Render(a)) => render(a),
        Command::Rig(RigCommand::Calibrate(a)) => calibrate(a),
        Command::Rig(RigCommand::Turntable(a)) => turntable(a),
        Command::Rig(RigCommand::Devices(a)) => devices(a),
        Command::Train(TrainCommand::Model(a)) => train_model(a),
        Command::Train(TrainCommand::Synth(a)) => train_synth(a),
    }
}

/// Asks the person at the rig, on the terminal.
struct TerminalOperator;

impl TerminalOperator {
    fn ask(&self, what: &str) -> kreisel_hal::Result<()> {
        if !std::io::stdin().is_terminal() {
            return Err(kreisel_hal::HalError::invalid(
                "operator",
                format!("{what}: needs a person at the terminal (stdin is not a terminal)"),
            ));
        }
        eprint!("{what} Press Enter when done. ");
        let _ = std::io::stderr().flush();
        let mut line = String::new();
        std::io::stdin()
            .lock()
            .read_line(&mut line)
            .map_err(|e| kreisel_hal::HalError::invalid("operator", e.to_string()))?;
        Ok(())
    }
}

impl Operator for TerminalOperator {
    fn clear_turntable(&mut self) -> kreisel_hal::Result<()> {
        self.ask("Take everything off the turntable for the background frame.")
    }
    fn place_object(&mut self, sequence: u32, resuming: bool) -> kreisel_hal::Result<()> {
        if resuming {
            self.ask(&format!(
                "Resuming sequence {sequence}: leave the object as it stands (or put it back exactly)."
            ))
        } else {
            self.ask(&format!(
                "Sequence {sequence}: put the object on the turntable with a new face up."
            ))
        }
    }
}

fn capture(a: CaptureArgs) -> Result<()> {
    let config = CaptureConfig {
        object: a.sim.object.clone(),
        sequences: a.sequences,
        stops: a.stops,
        max_dt: duration_ms(a.max_dt_ms, "--max-dt-ms")?,
        settle: Duration::from_millis(a.settle_ms),
        force: a.force,
        seed: a.sim.sim.then_some(a.sim.seed),
        calibration: match (&a.calibration, a.sim.sim) {
            (Some(p), _) => CalibrationSource::File(p.clone()),
            (None, true) => CalibrationSource::Turn {
                board: a.turn.board()?,
                rotation: a.turn.rotation(a.settle_ms, a.max_dt_ms)?,
            },
            (None, false) => bail!(
                "a real rig needs --calibration FILE: run `kreisel rig calibrate` after the cameras were last moved"
            ),
        },
        ..CaptureConfig::default()
    };
    let sim;
    let (mut rig, mut operator): (Rig, Box<dyn Operator>) = if a.sim.sim {
        sim = a.sim.rig()?;
        (sim.rig()?, Box::new(sim.operator()))
    } else {
        (a.devices.open()?, Box::new(TerminalOperator))
    };
    let bar = ProgressBar::new(u64::from(a.sequences * a.stops));
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} capture [{bar:40}] {pos}/{len} stops {msg} ({eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let mut on_progress = |p: &Progress| match p {
        Progress::Calibrating { done, total } => {
            bar.set_message(format!("calibration turn {done}/{total}"));
            bar.tick();
        }
        Progress::Started { total, done } => {
            bar.set_length(u64::from(*total));
            bar.set_position(u64::from(*done));
            if *done > 0 {
                bar.println(format!(
                    "resuming: {done} of {total} stops already captured"
                ));
            }
        }
        Progress::Sequence { sequence } => bar.set_message(format!("sequence {sequence}")),
        Progress::Stop {
            dt_ms, discarded, ..
        } => {
            bar.inc(1);
            if *discarded > 0 {
                bar.println(format!(
                    "{discarded} still(s) discarded, kept pair dt {dt_ms:.1} ms"
                ));
            }
        }
    };
    let summary = run_capture(
        &mut rig,
        operator.as_mut(),
        &config,
        &a.out,
        &mut on_progress,
    )
    .with_context(|| format!("capture into {}", a.out.display()))?;
    bar.finish_and_clear();
    println!(
        "captured {} pairs ({} discarded, largest kept dt {:.1} ms) into {}",
        summary.matched_pairs,
        summary.discarded_pairs,
        summary.max_kept_dt_ms,
        a.out.join("capture.json").display()
    );
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    if !a.sim.sim {
        bail!("`kreisel rig render` renders the simulated rig: pass --sim");
    }
    let sim = a.sim.rig()?;
    let mut tt = sim.open_turntable()?;
    tt.home()?;
    tt.rotate_to(a.angle_deg.to_radians())?;
    sim.clock().sleep(Duration::from_millis(500));
    sim.place_object(a.sequence);
    let mut written = kreisel_sim::preview::write_preview(&sim, &a.out)?;
    if let Some(count) = a.bin {
        if !(1..=60).contains(&count) {
            bail!("--bin {count} is not in 1..=60");
        }
        written.extend(kreisel_sim::preview::write_bin_preview(
            count, a.sim.seed, &a.out,
        )?);
    }
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

fn train_model(a: ModelArgs) -> Result<()> {
    use kreisel_trainer::mask::{MaskSettings, MaskShape};
    let mut masks = match &a.mask_settings {
        Some(p) => {
            let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_slice::<MaskSettings>(&bytes)
                .with_context(|| format!("{}: not mask settings", p.display()))?
        }
        None => MaskSettings::default(),
    };
    if let Some(t) = a.threshold {
        masks.threshold = Some(t);
    }
    if let Some(shape) = &a.shape {
        masks.shape = match shape.as_str() {
            "holes" => MaskShape::Holes,
            "convex" => MaskShape::Convex,
            "fill" => MaskShape::Fill,
            other => bail!("--shape {other}: expected holes, convex or fill"),
        };
    }
    let options = kreisel_trainer::model::ModelOptions {
        masks,
        alignment_overrides: a.alignment.clone(),
        symmetry: None,
    };
    eprintln!("building the object model of {} …", a.capture.display());
    let report = kreisel_trainer::model::build_model(&a.capture, &a.out, &options)
        .with_context(|| format!("object model of {}", a.capture.display()))?;
    if let Some(m) = &report.mask_iou {
        println!(
            "SR300 mask IoU vs ground truth: median {:.4}, min {:.4} over {} views",
            m.median, m.min, m.views
        );
    }
    if let Some(m) = &report.still_mask_iou {
        println!(
            "D3400 mask IoU vs ground truth: median {:.4}, min {:.4}",
            m.median, m.min
        );
    }
    for s in &report.alignment {
        println!(
            "sequence {}: {:?}, residual {} mm, overlap {:.2}{}{}",
            s.sequence,
            s.status,
            s.residual_rms_mm
                .map(|r| format!("{r:.2}"))
                .unwrap_or_else(|| "-".into()),
            s.overlap,
            match (s.rotation_deg, s.translation_mm) {
                (Some(r), Some(t)) => format!("; vs ground truth {r:.3}° / {t:.2} mm"),
                _ => String::new(),
            },
            s.reason
                .as_ref()
                .map(|r| format!(" ({r})"))
                .unwrap_or_default()
        );
    }
    println!(
        "{} views, {} model points → {}",
        report.views,
        report.model_points,
        a.out.join("report.json").display()
    );
    Ok(())
}

/// indicatif bars for the synthetic-data stages.
struct SynthBars {
    bar: std::sync::Mutex<Option<ProgressBar>>,
}

impl kreisel_trainer::synth::run::Progress for SynthBars {
    fn stage(&self, name: &str, total: u64) {
        let mut slot = self.bar.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(old) = slot.take() {
            old.finish();
        }
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "{{spinner}} {name:<20} [{{bar:40}}] {{pos}}/{{len}} ({{per_sec}}, {{eta}})"
            ))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        *slot = Some(bar);
    }

    fn advance(&self, n: u64) {
        if let Some(bar) = self.bar.lock().unwrap_or_else(|e| e.into_inner()).as_ref() {
            bar.inc(n);
        }
    }
}

fn train_synth(a: SynthArgs) -> Result<()> {
    use kreisel_trainer::synth::run::{run_synth, SynthConfig};
    if !(0.0..=1.0).contains(&a.occlusion) {
        bail!("--occlusion {}: a probability in [0, 1]", a.occlusion);
    }
    let mut config = SynthConfig {
        seed: a.seed,
        seg_scenes: a.seg_scenes,
        val_fraction: a.val_fraction,
        ..SynthConfig::default()
    };
    config.pose.per_view = a.pose_per_view;
    config.pose.size_px = a.pose_size;
    config.pose.occlusion_probability = a.occlusion;
    config.seg.size_px = a.size;
    config.backgrounds.bin_scenes = a.bin_backgrounds;
    config.backgrounds.built_in_photos = !a.no_built_in_photos;
    config.backgrounds.photo_dirs = a.backgrounds.clone();
    if a.pose_per_view == 0 {
        bail!("--pose-per-view 0: at least one sample per view");
    }
    let bars = SynthBars {
        bar: std::sync::Mutex::new(None),
    };
    let run = || run_synth(&a.models, &a.out, &config, a.force, &bars);
    let (summary, timings) = match a.threads {
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build()
            .context("--threads: starting the worker pool")?
            .install(run),
        None => run(),
    }
    .with_context(|| format!("synthetic data into {}", a.out.display()))?;
    if let Some(bar) = bars.bar.lock().unwrap_or_else(|e| e.into_inner()).take() {
        bar.finish();
    }
    for c in &summary.classes {
        println!(
            "class {} {}: views {}/{} (train/val), seg instances {}/{}, pose samples {}/{}",
            c.id,
            c.name,
            c.views.train,
            c.views.val,
            c.seg_instances.train,
            c.seg_instances.val,
            c.pose_samples.train,
            c.pose_samples.val
        );
    }
    println!(
        "{:.1} segmentation scenes/s, {:.1} pose samples/s on {} threads → {}",
        timings.seg_scenes_per_s,
        timings.pose_samples_per_s,
        timings.threads,
        a.out.join("summary.json").display()
    );
    Ok(())
}

fn calibrate(a: CalibrateArgs) -> Result<()> {
    let board_layout = a.turn.board()?;
    let board = board_from_layout(&board_layout).context("the tag board")?;
    let sim;
    let (frames, rgbd_k, still_k, truth) = if let Some(from) = &a.from {
        let folder = CaptureFolder::open(from)?;
        let frames = rotation_from_capture(&folder)?;
        let truth = folder.rig_truth()?;
        (
            frames,
            folder.session.rgbd.intrinsics,
            folder.session.still.intrinsics,
            truth,
        )
    } else {
        let (mut rig, mut operator): (Rig, Box<dyn Operator>) = if a.sim.sim {
            sim = a.sim.rig()?;
            (sim.rig()?, Box::new(sim.operator()))
        } else {
            (a.devices.open()?, Box::new(TerminalOperator))
        };
        let bar = ProgressBar::new(u64::from(a.turn.calibration_stops));
        let rotation = a.turn.rotation(a.settle_ms, a.max_dt_ms)?;
        let frames = capture_rotation(&mut rig, operator.as_mut(), &rotation, &mut |done, _| {
            bar.set_position(u64::from(done))
        })?;
        bar.finish_and_clear();
        (
            frames,
            rig.rgbd.intrinsics(),
            rig.still.intrinsics(),
            rig.truth.clone(),
        )
    };
    let run = calibrate_frames(
        &board,
        &rgbd_k,
        Some(&still_k),
        &frames,
        &AxisCheckConfig::default(),
    )
    .context("calibration")?;
    let (calibration, written) = write_calibration(&a.out, &run, truth.as_ref())?;
    let report = |name: &str, fit: &kreisel_capture::calibration::AxisFit| {
        println!(
            "{name}: turntable radius {:.1} mm seen from the camera, circle residual {:.2} mm RMS \
             (grid search {:.2} mm)",
            fit.least_squares.radius_m * 1e3,
            fit.least_squares.residual_rms_mm,
            fit.grid_search.residual_rms_mm
        );
    };
    report("SR300", &run.rgbd_fit);
    if let Some(f) = &run.still_fit {
        report("D3400", f);
    }
    if let Some(e) = &calibration.error_vs_ground_truth {
        println!(
            "against the simulator's truth: centre {:.3} mm, axis {:.4}°, extrinsics {:.3} mm / {:.4}°",
            e.centre_mm,
            e.axis_deg,
            e.extrinsics_mm.unwrap_or(f64::NAN),
            e.extrinsics_deg.unwrap_or(f64::NAN)
        );
    }
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

fn turntable(a: TurntableArgs) -> Result<()> {
    let sim;
    let mut tt: Box<dyn Turntable> = if a.device == "sim:turntable" {
        sim = SimRig::new(SimRigConfig::default())?;
        Box::new(sim.open_turntable()?)
    } else {
        device::open_turntable(&a.device)?
    };
    match a.action {
        TurntableAction::Home => {
            tt.home()?;
            println!("homed");
        }
        TurntableAction::Goto { angle_deg } => {
            if !angle_deg.is_finite() {
                bail!("angle {angle_deg} is not a number of degrees");
            }
            if !tt.status()?.homed {
                println!("not homed: homing first");
                tt.home()?;
            }
            let reached = tt.rotate_to(angle_deg.to_radians())?;
            println!("at {:.3}°", reached.to_degrees());
        }
        TurntableAction::Status => {
            let s = tt.status()?;
            let info = tt.info();
            println!(
                "{} ({}{}): {}, {}, at {:.3}°, target {:.3}°, speed {:.1}°/s",
                info.model,
                info.uri,
                info.firmware
                    .map(|f| format!(", firmware {f}"))
                    .unwrap_or_default(),
                if s.homed { "homed" } else { "not homed" },
                if s.moving { "moving" } else { "standing" },
                s.angle_rad.to_degrees(),
                s.target_rad.to_degrees(),
                s.speed_rad_s.to_degrees()
            );
        }
    }
    Ok(())
}

fn devices(a: DevicesArgs) -> Result<()> {
    println!("serial ports (turntables, serial:<path>):");
    match serial_ports() {
        Ok(ports) if ports.is_empty() => println!("  none"),
        Ok(ports) => ports.iter().for_each(|p| println!("  serial:{p}")),
        Err(e) => println!("  cannot list: {e}"),
    }
    println!("still cameras (gphoto2:):");
    #[cfg(feature = "gphoto2")]
    print_cameras(kreisel_hal::gphoto::list_cameras());
    #[cfg(not(feature = "gphoto2"))]
    println!("  (this build has no gphoto2 support: build with --features gphoto2)");
    println!("RGB-D cameras (realsense:):");
    #[cfg(feature = "realsense")]
    print_cameras(kreisel_hal::realsense::list_devices());
    #[cfg(not(feature = "realsense"))]
    println!("  (this build has no librealsense support: build with --features realsense)");
    if a.sim {
        let sim = SimRig::new(SimRigConfig::default())?;
        let mut tt = sim.open_turntable()?;
        println!("simulated rig (--sim):");
        for info in [
            kreisel_hal::device::RgbdCamera::info(&sim.open_rgbd()),
            kreisel_hal::device::StillCamera::info(&sim.open_still()),
            tt.info(),
        ] {
            println!(
                "  {} ({}, firmware {})",
                info.uri,
                info.model,
                info.firmware.unwrap_or_default()
            );
        }
        let _ = tt.status()?;
    }
    Ok(())
}

#[cfg(any(feature = "gphoto2", feature = "realsense"))]
fn print_cameras(found: kreisel_hal::Result<Vec<kreisel_hal::device::DeviceInfo>>) {
    match found {
        Ok(cams) if cams.is_empty() => println!("  none found"),
        Ok(cams) => cams
            .iter()
            .for_each(|c| println!("  {} ({})", c.uri, c.model)),
        Err(e) => println!("  cannot list: {e}"),
    }
}

/// Serial ports from /sys/class/tty that have a real device behind them.
fn serial_ports() -> Result<Vec<String>> {
    let mut out = Vec::new();
    let dir = std::path::Path::new("/sys/class/tty");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(out);
    };
    for e in entries.flatten() {
        // Ports with a driver behind them (USB adapters, on-board UARTs) have a `device` link.
        if e.path().join("device").exists() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with("ttyUSB") || name.starts_with("ttyACM") || name.starts_with("ttyS")
            {
                out.push(format!("/dev/{name}"));
            }
        }
    }
    out.sort();
    Ok(out)
}
