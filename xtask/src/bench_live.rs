//! A peer timed in the same run as ours, case by case: one of the
//! `xtask/peers/` scripts in its `--serve` mode, asked for a case's samples
//! between our own. The VM this runs on drifts by up to 2x within an hour,
//! so a ratio of figures minutes apart can be the drift's; figures that
//! alternate within seconds, in rounds that swap who goes first, share it.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use anyhow::{bail, Context, Result};

use crate::bench_record::{Peer, Summary};

/// Where a group's peer figures come from, as the command line asks.
#[derive(Clone, Copy, Debug)]
pub enum PeerArgs<'a> {
    /// The medians measured on this kind of machine (`data/peers/RESULTS.md`).
    Builtin,
    /// A file of the peer script's output, run in the same session.
    File(&'a Path),
    /// The peer script started with this interpreter and timed case by
    /// case between ours, in `rounds` rounds.
    Live {
        /// The Python interpreter.
        python: &'a Path,
        /// Rounds a case.
        rounds: usize,
        /// Samples a round for each side, if not the group's protocol.
        round_samples: Option<usize>,
    },
}

/// [`PeerArgs`] made ready: the file read, or the script started.
pub enum PeerSource<T> {
    /// The built-in medians.
    Builtin,
    /// The figures read from a file.
    File(T),
    /// The running script.
    Live {
        /// The script.
        peer: LivePeer,
        /// Rounds a case.
        rounds: usize,
        /// Samples a round for each side, if not the group's protocol.
        round_samples: Option<usize>,
    },
}

impl<T> PeerSource<T> {
    /// The samples a side takes a round when a live peer's rounds ask for
    /// their own count (`--round-samples`), in place of the group's
    /// protocol.
    pub fn round_samples(&self) -> Option<usize> {
        match self {
            Self::Live { round_samples, .. } => *round_samples,
            _ => None,
        }
    }

    /// Makes `args` ready: a file read with `read`, or
    /// `xtask/peers/<script>` started with `envs` set for it.
    ///
    /// # Errors
    /// `read`'s, or the interpreter cannot be started.
    pub fn start(
        args: PeerArgs<'_>,
        read: impl FnOnce(&Path) -> Result<T>,
        script: &str,
        envs: &[(&str, &str)],
    ) -> Result<Self> {
        Ok(match args {
            PeerArgs::Builtin => Self::Builtin,
            PeerArgs::File(p) => Self::File(read(p)?),
            PeerArgs::Live {
                python,
                rounds,
                round_samples,
            } => Self::Live {
                peer: LivePeer::spawn(
                    python,
                    &crate::workspace_root().join("xtask/peers").join(script),
                    envs,
                )?,
                rounds,
                round_samples,
            },
        })
    }
}

/// A running peer script.
pub struct LivePeer {
    script: PathBuf,
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

/// One answer of a peer script.
#[derive(serde::Deserialize)]
struct Answer {
    #[serde(default)]
    samples: Vec<f64>,
    #[serde(default)]
    error: Option<String>,
}

impl LivePeer {
    /// Starts `python script --serve`, with `envs` set for it.
    ///
    /// # Errors
    /// The interpreter cannot be started.
    pub fn spawn(python: &Path, script: &Path, envs: &[(&str, &str)]) -> Result<Self> {
        let mut cmd = Command::new(python);
        cmd.arg(script)
            .arg("--serve")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        for (k, v) in envs {
            // The caller's own setting wins.
            if std::env::var_os(k).is_none() {
                cmd.env(k, v);
            }
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {} {}", python.display(), script.display()))?;
        let stdin = child.stdin.take().context("the peer's stdin")?;
        let stdout = BufReader::new(child.stdout.take().context("the peer's stdout")?);
        Ok(Self {
            script: script.to_path_buf(),
            child,
            stdin,
            stdout,
        })
    }

    /// The peer's samples (ms) for one request, a JSON object the script
    /// reads.
    ///
    /// # Errors
    /// The script exited, answered with an error, or answered with
    /// something other than positive samples; the error names the script.
    pub fn samples(&mut self, request: &serde_json::Value) -> Result<Vec<f64>> {
        let name = self.script.display().to_string();
        let exited = || format!("{name} exited before answering {request} (its errors are above)");
        match writeln!(self.stdin, "{request}").and_then(|()| self.stdin.flush()) {
            Ok(()) => {}
            // Its end of the pipe is closed: it has exited.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => bail!(exited()),
            Err(e) => return Err(e).with_context(|| format!("{name}: sending {request}")),
        }
        let mut line = String::new();
        let n = self
            .stdout
            .read_line(&mut line)
            .with_context(|| format!("{name}: reading the answer to {request}"))?;
        if n == 0 {
            bail!(exited());
        }
        parse_answer(&line).with_context(|| format!("{name}: the answer to {request}"))
    }
}

impl Drop for LivePeer {
    fn drop(&mut self) {
        // The script keeps nothing that a stop would lose.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn parse_answer(line: &str) -> Result<Vec<f64>> {
    let a: Answer =
        serde_json::from_str(line).with_context(|| format!("not an answer: {}", line.trim()))?;
    if let Some(e) = a.error {
        bail!("the peer failed: {e}");
    }
    if a.samples.is_empty() {
        bail!("field samples: no samples");
    }
    if let Some(bad) = a.samples.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
        bail!("field samples: {bad} is not a positive number of ms");
    }
    Ok(a.samples)
}

/// Ours and the peer's samples over `rounds` rounds, each timing both, ours
/// first in even rounds and the peer first in odd ones.
pub struct Interleaved {
    /// Our samples, all rounds.
    pub ours: Vec<f64>,
    /// The peer's samples, all rounds.
    pub peer: Vec<f64>,
    /// Each round's speed-up: the peer's median over ours.
    pub rounds: Vec<f64>,
    /// Each round's medians, ours then the peer's.
    pub round_medians: Vec<[f64; 2]>,
}

impl Interleaved {
    /// Runs the rounds.
    ///
    /// # Errors
    /// Either side's error.
    pub fn run(
        rounds: usize,
        mut ours: impl FnMut() -> Result<Vec<f64>>,
        mut peer: impl FnMut() -> Result<Vec<f64>>,
    ) -> Result<Self> {
        let mut out = Self {
            ours: Vec::new(),
            peer: Vec::new(),
            rounds: Vec::new(),
            round_medians: Vec::new(),
        };
        for r in 0..rounds.max(1) {
            let (o, p) = if r % 2 == 0 {
                let o = ours()?;
                (o, peer()?)
            } else {
                let p = peer()?;
                (ours()?, p)
            };
            let m = [Summary::of(&o).median, Summary::of(&p).median];
            out.rounds.push(m[1] / m[0]);
            out.round_medians.push(m);
            out.ours.extend(o);
            out.peer.extend(p);
        }
        Ok(out)
    }

    /// Our summary over all rounds, and the peer's beside it.
    pub fn summaries(&self, tool: &'static str) -> (Summary, Peer) {
        let s = Summary::of(&self.ours);
        let p = Summary::of(&self.peer);
        let peer = Peer {
            tool,
            median: p.median,
            speedup: p.median / s.median,
            rounds: self.rounds.clone(),
            round_medians: self.round_medians.clone(),
            paired: Peer::paired_of(&self.rounds),
            round_quartiles: Peer::quartiles_of(&self.rounds),
        };
        (s, peer)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn answers_are_samples_or_named_errors() {
        assert_eq!(
            parse_answer("{\"samples\": [1.5, 2.0]}\n").unwrap(),
            [1.5, 2.0]
        );
        let e = format!(
            "{:#}",
            parse_answer("{\"error\": \"KeyError: 'x'\"}").unwrap_err()
        );
        assert!(e.contains("KeyError"), "{e}");
        let e = format!("{:#}", parse_answer("{\"samples\": [1, -2]}").unwrap_err());
        assert!(e.contains("samples") && e.contains("-2"), "{e}");
        let e = format!("{:#}", parse_answer("{\"samples\": []}").unwrap_err());
        assert!(e.contains("no samples"), "{e}");
        let e = format!("{:#}", parse_answer("Traceback").unwrap_err());
        assert!(e.contains("Traceback"), "{e}");
    }

    #[test]
    fn rounds_alternate_who_goes_first() {
        let order = std::cell::RefCell::new(Vec::new());
        let r = Interleaved::run(
            3,
            || {
                order.borrow_mut().push('o');
                Ok(vec![2.0])
            },
            || {
                order.borrow_mut().push('p');
                Ok(vec![3.0, 5.0])
            },
        )
        .unwrap();
        assert_eq!(order.into_inner(), ['o', 'p', 'p', 'o', 'o', 'p']);
        assert_eq!(r.rounds, [2.0, 2.0, 2.0]);
        assert_eq!(r.round_medians, [[2.0, 4.0]; 3]);
        let (s, p) = r.summaries("peer");
        assert_eq!((s.median, p.median, p.speedup), (2.0, 4.0, 2.0));
        assert_eq!(p.paired, Some(2.0));
        assert_eq!(p.round_quartiles, Some([2.0; 3]));
    }

    /// The machine three times slower in the second round, which gave
    /// ours fewer samples and the peer more: pooled, the medians compare
    /// ours in the fast phase with the peer in the slow one; round by
    /// round, the drift cancels.
    #[test]
    fn the_paired_speed_up_is_free_of_a_drift_between_rounds() {
        let round = std::cell::Cell::new(0);
        let r = Interleaved::run(
            2,
            || {
                Ok(if round.get() < 2 {
                    vec![1.0; 3]
                } else {
                    vec![3.0]
                })
            },
            || {
                let s = if round.get() < 2 {
                    vec![1.2]
                } else {
                    vec![3.6; 3]
                };
                round.set(round.get() + 2);
                Ok(s)
            },
        )
        .unwrap();
        assert_eq!(r.round_medians, [[1.0, 1.2], [3.0, 3.6]]);
        let (s, p) = r.summaries("peer");
        assert_eq!((s.median, p.median), (1.0, 3.6));
        assert_eq!(p.round_medians, r.round_medians);
        assert!((p.speedup - 3.6).abs() < 1e-12, "{}", p.speedup);
        let paired = p.paired.unwrap();
        assert!((paired - 1.2).abs() < 1e-12, "{paired}");
    }

    /// A script that answers as the peers do, run through a real process
    /// (the interpreter is `sh`, which every test machine has).
    #[test]
    fn a_peer_process_answers_and_its_exit_is_an_error() {
        let script = testkit::tmp_file(
            "live-peer",
            "peer.sh",
            "read line; echo '{\"samples\": [4.0, 6.0]}'; read line; echo '{\"error\": \"no such case\"}'\n",
        );
        let mut p = LivePeer::spawn(Path::new("sh"), &script, &[]).unwrap();
        let req = serde_json::json!({"case": "a"});
        assert_eq!(p.samples(&req).unwrap(), [4.0, 6.0]);
        let e = format!("{:#}", p.samples(&req).unwrap_err());
        assert!(e.contains("peer.sh") && e.contains("no such case"), "{e}");
        let e = format!("{:#}", p.samples(&req).unwrap_err());
        assert!(e.contains("exited"), "{e}");
    }
}
