//! The firmware thread: reads lines from the pty master, answers them (reply cache, injected
//! faults), and handles the cable being pulled and put back.

use super::pty::{plug, Link};
use super::{lock, Shared};
use kreisel_hal::clock::Clock;
use kreisel_hal::error::Result;
use kreisel_hal::turntable::protocol::{
    self, decode_request, encode_reply, Command, DecodeError, ErrorCode, LineEvent, LineReader,
    Outcome, Reply, ReplyBody, Request, REQUEST_START,
};
use rand::Rng;
use rand_pcg::Pcg64Mcg;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub(super) enum Control {
    Unplug(mpsc::Sender<Result<()>>),
    Replug(mpsc::Sender<Result<()>>),
}

/// The firmware thread.
pub(super) struct Worker {
    pub(super) shared: Arc<Shared>,
    pub(super) clock: Arc<dyn Clock>,
    pub(super) link_path: PathBuf,
    pub(super) link: Option<Link>,
    pub(super) reader: LineReader,
    /// Last executed request (its frame bytes) and the reply sent.
    pub(super) cache: Option<(u16, Vec<u8>, Vec<u8>)>,
    pub(super) rng: Pcg64Mcg,
    pub(super) replug_at: Option<Instant>,
    pub(super) control: mpsc::Receiver<Control>,
}

impl Worker {
    pub(super) fn run(mut self) {
        let mut buf = [0u8; 256];
        while !self.shared.stop.load(Ordering::SeqCst) {
            let msg = if self.link.is_some() {
                self.control.try_recv().ok()
            } else {
                self.control.recv_timeout(Duration::from_millis(5)).ok()
            };
            match msg {
                Some(Control::Unplug(ack)) => {
                    self.unplug();
                    let _ = ack.send(Ok(()));
                }
                Some(Control::Replug(ack)) => {
                    let _ = ack.send(self.replug());
                }
                None => {}
            }
            if self.replug_at.is_some_and(|t| Instant::now() >= t) {
                if let Err(e) = self.replug() {
                    tracing::error!("simulated turntable: replug failed: {e}");
                }
            }
            let Some(link) = self.link.as_mut() else {
                continue;
            };
            match link.master.read(&mut buf) {
                Ok(0) => {}
                Ok(n) => {
                    for event in self.reader.push(&buf[..n]) {
                        self.handle(event);
                        if self.link.is_none() {
                            break;
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    tracing::debug!("simulated turntable: read: {e}");
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        }
        let _ = std::fs::remove_file(&self.link_path);
    }

    fn unplug(&mut self) {
        if self.link.take().is_some() {
            lock(&self.shared.motion).power_off(self.clock.now_ns());
        }
        self.shared.plugged.store(false, Ordering::SeqCst);
        self.replug_at = None;
        let _ = std::fs::remove_file(&self.link_path);
    }

    fn replug(&mut self) -> Result<()> {
        self.replug_at = None;
        if self.link.is_some() {
            return Ok(());
        }
        let link = plug(&self.link_path)?;
        self.link = Some(link);
        self.reader.clear();
        self.cache = None;
        lock(&self.shared.motion).power_on(self.clock.now_ns());
        lock(&self.shared.stats).power_ons += 1;
        self.shared.plugged.store(true, Ordering::SeqCst);
        Ok(())
    }

    fn handle(&mut self, event: LineEvent) {
        let silent = lock(&self.shared.injection).silent;
        let line = match event {
            LineEvent::TooLong => {
                if silent {
                    lock(&self.shared.stats).ignored_while_silent += 1;
                } else {
                    self.send(&Reply {
                        seq: 0,
                        outcome: Outcome::Err {
                            code: ErrorCode::TooLong,
                            text: format!("line exceeds {} bytes", protocol::MAX_LINE_LEN),
                        },
                    });
                }
                return;
            }
            LineEvent::Line(l) => l,
        };
        if silent {
            lock(&self.shared.stats).ignored_while_silent += 1;
            return;
        }
        match decode_request(&line) {
            Ok(request) => self.handle_request(request, &line),
            // Pure noise (no frame start) is not answered.
            Err(DecodeError::NoFrame) => {}
            Err(e) => {
                if matches!(
                    e,
                    DecodeError::Checksum { .. } | DecodeError::MissingChecksum
                ) {
                    lock(&self.shared.stats).checksum_errors += 1;
                }
                self.send(&Reply {
                    seq: e.seq().unwrap_or(0),
                    outcome: Outcome::Err {
                        code: e.error_code(),
                        text: e.to_string(),
                    },
                });
            }
        }
    }

    fn handle_request(&mut self, request: Request, line: &[u8]) {
        lock(&self.shared.stats).requests += 1;
        let pull = {
            let mut inj = lock(&self.shared.injection);
            match inj.cable_pull.as_mut() {
                Some((n, down)) if *n <= 1 => {
                    let down = *down;
                    inj.cable_pull = None;
                    Some(down)
                }
                Some((n, _)) => {
                    *n -= 1;
                    None
                }
                None => None,
            }
        };
        if let Some(down) = pull {
            tracing::debug!("simulated turntable: cable pulled at {}", request.command);
            self.unplug();
            self.replug_at = Some(Instant::now() + down);
            return;
        }
        // The cache key: the frame's bytes from its `@` through its checksum digits (noise
        // before it and a trailing `\r` do not count).
        let begin = line.iter().rposition(|&b| b == REQUEST_START).unwrap_or(0);
        let mut frame = line[begin..].to_vec();
        if frame.last() == Some(&b'\r') {
            frame.pop();
        }
        if let Some((seq, cached_frame, reply)) = &self.cache {
            if *seq == request.seq && *cached_frame == frame {
                let reply = reply.clone();
                lock(&self.shared.stats).replayed += 1;
                self.send_bytes(reply);
                return;
            }
        }
        if request.command == Command::Hello {
            self.cache = None;
        }
        let now = self.clock.now_ns();
        let outcome = lock(&self.shared.motion).execute(request.command, now);
        {
            let mut stats = lock(&self.shared.stats);
            stats.executed += 1;
            if matches!(
                outcome,
                Outcome::Ok(ReplyBody::Home | ReplyBody::Goto { .. } | ReplyBody::Move { .. })
            ) {
                stats.motions_started += 1;
            }
        }
        let bytes = encode_reply(&Reply {
            seq: request.seq,
            outcome,
        });
        self.cache = Some((request.seq, frame, bytes.clone()));
        let dropped = {
            let mut inj = lock(&self.shared.injection);
            match inj.drop_replies_to.as_mut() {
                Some((name, n)) if name == request.command.name() && *n > 0 => {
                    *n -= 1;
                    true
                }
                _ => false,
            }
        };
        if !dropped {
            self.send_bytes(bytes);
        }
    }

    fn send(&mut self, reply: &Reply) {
        self.send_bytes(encode_reply(reply));
    }

    fn send_bytes(&mut self, mut bytes: Vec<u8>) {
        let (garbage, drop, corrupt) = {
            let mut inj = lock(&self.shared.injection);
            let g = std::mem::take(&mut inj.garbage_bytes);
            let d = inj.drop_replies > 0;
            if d {
                inj.drop_replies -= 1;
            }
            let c = !d && inj.corrupt_replies > 0;
            if c {
                inj.corrupt_replies -= 1;
            }
            (g, d, c)
        };
        let mut out: Vec<u8> = (0..garbage).map(|_| self.rng.random::<u8>()).collect();
        if !drop {
            if corrupt && bytes.len() > 2 {
                let i = self.rng.random_range(1..bytes.len() - 1);
                bytes[i] ^= 0x01;
            }
            out.extend_from_slice(&bytes);
        }
        if out.is_empty() {
            return;
        }
        if let Some(link) = self.link.as_mut() {
            if let Err(e) = link
                .master
                .write_all(&out)
                .and_then(|_| link.master.flush())
            {
                tracing::debug!("simulated turntable: write: {e}");
            }
        }
    }
}
