//! Long work the page starts: a capture (which can be paused and resumed) or an object model
//! build. One at a time, on its own thread; the page polls [`JobView`].
//!
//! A job holds no state the files do not: a paused capture is a capture folder with some stops
//! on disk (running it again resumes it, as `kreisel rig capture` does), a finished one has its
//! `capture.json`, and an object model is its folder.

use super::confine::DataRoot;
use super::ApiError;
use crate::workstation::RigChoice;
use kreisel_capture::session::{run_capture, CaptureConfig, Progress};
use kreisel_hal::rig::Operator;
use kreisel_hal::HalError;
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};

/// What a job is doing, as the page sees it.
#[derive(Debug, Clone, Serialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Running,
    /// A capture stopped on request; resuming runs it again.
    Paused,
    Done,
    Failed,
}

/// `GET /api/job`.
#[derive(Debug, Clone, Serialize)]
pub struct JobView {
    /// `capture` or `model`.
    pub kind: String,
    /// The folder it writes, relative to the data folder.
    pub target: String,
    pub state: JobState,
    /// Steps done and in all (capture stops; the calibration turn's stops while it runs).
    pub done: u32,
    pub total: u32,
    /// What it is doing now.
    pub message: String,
    /// The newest frame written, relative to the data folder.
    pub latest_frame: Option<String>,
    /// The last [`RECENT_FRAMES`] frames this job wrote, newest first (the latest among them),
    /// so that a page polling now and then still shows them all.
    pub recent_frames: Vec<String>,
    /// A question for the person at a real rig (answered by `POST /api/operator/continue`).
    pub prompt: Option<String>,
    /// The whole error chain of a failed job.
    pub error: Option<String>,
    /// Seconds since it started.
    pub seconds: f64,
}

/// How many of a job's newest frames [`JobView::recent_frames`] keeps.
pub const RECENT_FRAMES: usize = 6;

/// `frame` first in `recent` (once), at most [`RECENT_FRAMES`] kept.
fn push_recent(recent: &mut Vec<String>, frame: &str) {
    recent.retain(|f| f != frame);
    recent.insert(0, frame.to_string());
    recent.truncate(RECENT_FRAMES);
}

/// The one job slot.
#[derive(Default)]
pub struct Jobs {
    current: Mutex<Option<Arc<Job>>>,
}

/// A running or ended job.
pub struct Job {
    view: Mutex<JobView>,
    started: std::time::Instant,
    interrupt: Arc<AtomicBool>,
    answer: Arc<(Mutex<bool>, Condvar)>,
}

impl Job {
    fn new(kind: &str, target: String, message: &str) -> Arc<Job> {
        Arc::new(Job {
            view: Mutex::new(JobView {
                kind: kind.into(),
                target,
                state: JobState::Running,
                done: 0,
                total: 0,
                message: message.into(),
                latest_frame: None,
                recent_frames: Vec::new(),
                prompt: None,
                error: None,
                seconds: 0.0,
            }),
            started: std::time::Instant::now(),
            interrupt: Arc::new(AtomicBool::new(false)),
            answer: Arc::new((Mutex::new(false), Condvar::new())),
        })
    }

    fn update(&self, f: impl FnOnce(&mut JobView)) {
        f(&mut self.view.lock().unwrap_or_else(|p| p.into_inner()));
    }

    /// The job as the page sees it now.
    pub fn view(&self) -> JobView {
        let mut v = self
            .view
            .lock()
            .map(|v| v.clone())
            .unwrap_or_else(|p| p.into_inner().clone());
        if v.state == JobState::Running {
            v.seconds = self.started.elapsed().as_secs_f64();
        }
        v
    }
}

impl Jobs {
    /// The current (or last) job.
    pub fn current(&self) -> Option<JobView> {
        self.slot().as_ref().map(|j| j.view())
    }

    fn slot(&self) -> std::sync::MutexGuard<'_, Option<Arc<Job>>> {
        self.current.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Starts `work` on its own thread unless a job is running (409).
    fn start(
        &self,
        kind: &str,
        target: String,
        message: &str,
        work: impl FnOnce(Arc<Job>) -> anyhow::Result<String> + Send + 'static,
    ) -> Result<JobView, ApiError> {
        let mut slot = self.slot();
        if let Some(j) = slot.as_ref() {
            let v = j.view();
            if v.state == JobState::Running {
                return Err(ApiError::conflict(format!(
                    "a {} job into {} is running; pause it or wait for it",
                    v.kind, v.target
                )));
            }
        }
        let job = Job::new(kind, target, message);
        *slot = Some(job.clone());
        drop(slot);
        let view = job.view();
        std::thread::spawn(move || {
            let result = work(job.clone());
            job.update(|v| {
                v.seconds = job.started.elapsed().as_secs_f64();
                v.prompt = None;
                match result {
                    Ok(message) => {
                        v.state = JobState::Done;
                        v.message = message;
                    }
                    Err(e) => {
                        let interrupted = e.chain().any(|c| {
                            matches!(c.downcast_ref(), Some(HalError::Interrupted { .. }))
                        });
                        v.state = if interrupted {
                            JobState::Paused
                        } else {
                            JobState::Failed
                        };
                        v.message = if interrupted {
                            format!("paused after {} of {} stops", v.done, v.total)
                        } else {
                            "failed".into()
                        };
                        v.error = Some(format!("{e:#}"));
                    }
                }
            });
        });
        Ok(view)
    }

    /// Asks the running capture to stop before its next stop (409 when none runs).
    pub fn pause(&self) -> Result<JobView, ApiError> {
        let slot = self.slot();
        match slot.as_ref() {
            Some(j) if j.view().kind == "capture" && j.view().state == JobState::Running => {
                j.interrupt.store(true, Ordering::SeqCst);
                j.update(|v| v.message = "pausing after this stop".into());
                Ok(j.view())
            }
            _ => Err(ApiError::conflict("no capture is running")),
        }
    }

    /// The person at a real rig says the turntable is ready (409 when nobody asked).
    pub fn answer(&self) -> Result<JobView, ApiError> {
        let slot = self.slot();
        match slot.as_ref() {
            Some(j) if j.view().prompt.is_some() => {
                let (lock, cv) = &*j.answer;
                *lock.lock().unwrap_or_else(|p| p.into_inner()) = true;
                cv.notify_all();
                Ok(j.view())
            }
            _ => Err(ApiError::conflict(
                "the rig is not waiting for the operator",
            )),
        }
    }

    /// Captures (or resumes capturing) into `out`.
    pub fn capture(&self, request: CaptureJob) -> Result<JobView, ApiError> {
        let target = request.target.clone();
        self.start("capture", target, "starting", move |job| run(&job, request))
    }

    /// Builds the object model of `capture` into `out`.
    pub fn model(
        &self,
        capture: PathBuf,
        out: PathBuf,
        target: String,
    ) -> Result<JobView, ApiError> {
        self.start("model", target, "masks, alignment, views", move |_| {
            crate::rig::model_of(&capture, &out)?;
            Ok(format!("object model written to {}", out.display()))
        })
    }
}

/// What a capture job needs.
pub struct CaptureJob {
    /// The rig it runs on.
    pub rig: RigChoice,
    /// The capture's configuration (`interrupt` is set by the job).
    pub config: CaptureConfig,
    /// The capture folder.
    pub out: PathBuf,
    /// `out` relative to the data folder.
    pub target: String,
    /// The data folder (for the page's frame paths).
    pub data: DataRoot,
}

fn run(job: &Arc<Job>, mut request: CaptureJob) -> anyhow::Result<String> {
    request.config.interrupt = Some(job.interrupt.clone());
    let mut open = request.rig.open()?;
    let mut operator: Box<dyn Operator> = if open.sim.is_some() {
        std::mem::replace(&mut open.operator, Box::new(NoOperator))
    } else {
        Box::new(PageOperator { job: job.clone() })
    };
    if let Some(sim) = &open.sim {
        // What the simulated object was loaded from: its file, or (a procedural object under
        // another class name) its procedural name, so that a resume loads the same object.
        let object = sim.object();
        request.config.object_source = match &object.source {
            Some(p) => Some(p.display().to_string()),
            None if object.name != request.config.object => Some(object.name.clone()),
            None => None,
        };
        request.config.warnings = object.warnings.clone();
    }
    let out = request.out.clone();
    let data = request.data.clone();
    let mut on_progress = |p: &Progress| match p {
        Progress::Calibrating { done, total } => job.update(|v| {
            v.message = format!("calibration turn {done}/{total}");
        }),
        Progress::Started { total, done } => job.update(|v| {
            v.total = *total;
            v.done = *done;
            v.message = if *done > 0 {
                format!("resuming: {done} of {total} stops on disk")
            } else {
                "capturing".into()
            };
        }),
        Progress::Sequence { sequence } => job.update(|v| {
            v.message = format!("sequence {sequence}");
        }),
        Progress::Stop { sequence, stop, .. } => {
            let frame = out
                .join(kreisel_hal::capture::stop_dir(*sequence, *stop))
                .join("rgb.png");
            let rel = data.relative(&frame);
            job.update(|v| {
                v.done += 1;
                v.message = format!("sequence {sequence} stop {stop}");
                if let Some(r) = &rel {
                    push_recent(&mut v.recent_frames, r);
                }
                v.latest_frame = rel;
            });
        }
    };
    let summary = run_capture(
        &mut open.rig,
        operator.as_mut(),
        &request.config,
        &request.out,
        &mut on_progress,
    )?;
    Ok(format!(
        "captured {} pairs ({} discarded, largest kept dt {:.1} ms)",
        summary.matched_pairs, summary.discarded_pairs, summary.max_kept_dt_ms
    ))
}

/// Stands in for the simulated operator once it was taken out of the open rig.
struct NoOperator;

impl Operator for NoOperator {
    fn clear_turntable(&mut self) -> kreisel_hal::Result<()> {
        Ok(())
    }
    fn place_object(&mut self, _: u32, _: bool) -> kreisel_hal::Result<()> {
        Ok(())
    }
}

/// The person at a real rig, asked on the page: the capture waits until the page answers
/// (`POST /api/operator/continue`) or the capture is paused.
struct PageOperator {
    job: Arc<Job>,
}

impl PageOperator {
    fn ask(&self, what: String) -> kreisel_hal::Result<()> {
        let job = &self.job;
        job.update(|v| v.prompt = Some(what.clone()));
        let (lock, cv) = &*job.answer;
        let mut answered = lock.lock().unwrap_or_else(|p| p.into_inner());
        while !*answered {
            if job.interrupt.load(Ordering::SeqCst) {
                job.update(|v| v.prompt = None);
                return Err(HalError::Interrupted {
                    what: format!("waiting for the operator: {what}"),
                    done: job.view().done,
                    total: job.view().total,
                });
            }
            let (guard, _) = cv
                .wait_timeout(answered, std::time::Duration::from_millis(200))
                .unwrap_or_else(|p| p.into_inner());
            answered = guard;
        }
        *answered = false;
        job.update(|v| v.prompt = None);
        Ok(())
    }
}

impl Operator for PageOperator {
    fn clear_turntable(&mut self) -> kreisel_hal::Result<()> {
        self.ask("Take everything off the turntable for the background frame.".into())
    }
    fn place_object(&mut self, sequence: u32, resuming: bool) -> kreisel_hal::Result<()> {
        self.ask(if resuming {
            format!("Resuming sequence {sequence}: leave the object as it stands.")
        } else {
            format!("Sequence {sequence}: put the object on the turntable with a new face up.")
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recent_frames_keep_the_newest_first_once_and_at_most_six() {
        let mut r = Vec::new();
        for i in 0..8 {
            push_recent(&mut r, &format!("f{i}"));
        }
        assert_eq!(r, ["f7", "f6", "f5", "f4", "f3", "f2"]);
        push_recent(&mut r, "f4");
        assert_eq!(r, ["f4", "f7", "f6", "f5", "f3", "f2"]);
    }
}
