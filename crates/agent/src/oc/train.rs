//! PPO training of the option-critic over synchronised environments
//! (paper section 3.2 and Algorithm 1).
//!
//! One update: every environment runs `macro_steps_per_update`
//! decisions of the current policy; then `epochs` passes over mini-batches
//! of environments minimise the method's loss, with gradient-norm clipping
//! and Adam. How a method decides and what it minimises is its
//! [`Learner`]: [`OptionLearner`] (option by epsilon-greedy argmax V,
//! terminated with Bernoulli(beta) after each macro-action, intra-option
//! actions from the squashed Gaussians; the clipped surrogate, the
//! option-value regression and the termination loss, with an entropy
//! bonus) or [`AtomicLearner`] (one atomic action per step from the
//! categorical policy; the clipped surrogate, the value regression and the
//! entropy bonus).
//!
//! Batch norm: the network is always evaluated with its running
//! statistics (the rollout's and the update's log-probabilities must come
//! from the same function for the PPO ratio). After each update the map
//! encoder's statistics are set to those of the rollout's states
//! (`TrainConfig::norm_stats`), so the next rollout and its update share
//! them and the encoder's output follows the map.
//!
//! Data-parallel training ([`Trainer::distribute`]): each rank runs its
//! own environments on its own episodes and sampling stream; the
//! mini-batch gradients and the batch-norm statistics are averaged over
//! the ranks ([`crate::oc::collective`]), so every rank applies the same
//! Adam step to the same parameters. The episode budget, epsilon's decay
//! and the metrics count all ranks' episodes and decisions; a checkpoint
//! carries every rank's counters and sampling state.

use std::sync::atomic::{AtomicBool, Ordering};

use nn::{clip_grad_norm, Adam, AdamConfig, Grads, Graph, ParamStore, Rng, Tensor, Var, Workspace};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::macros::MacroConfig;
use crate::oc::act::{sample_categorical, LOOK, NAVIGATE};
use crate::oc::checkpoint::{self, Counters, RankState, SlotAction, SlotState};
use crate::oc::collective::{self, Collective, Single};
use crate::oc::config::{NormStats, TrainConfig};
use crate::oc::error::TrainError;
use crate::oc::loss::{
    advantages, gae, lambda_targets, ppo_clip_loss, squashed_log_prob, termination_coefs,
    termination_loss, value_loss, Transition,
};
use crate::oc::method::{Acting, Method, ATOMIC};
use crate::oc::net::{OptionCriticNet, ATOMIC_ACTIONS};
use crate::oc::options::OptionRunner;
use crate::oc::policy::{
    atomic_heads_of, batch_inputs, decide, heads_of, observe_env, rgb_features_of, state_input,
    HeadVals, PolicyEnv, StateIn,
};

/// One update's figures, for `metrics.jsonl`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateMetrics {
    /// Counters after the update.
    pub counters: Counters,
    /// Final coverage of the episodes that finished during this rollout.
    pub finished_coverage: Vec<f64>,
    /// Mean reward per macro-step (the learner's: coverage gained less
    /// `step_cost` per step and `decision_cost` per decision).
    pub mean_reward: f32,
    /// Fraction of macro-steps that looked around.
    pub look_fraction: f32,
    /// Mean PPO surrogate loss.
    pub policy_loss: f32,
    /// Mean option-value loss.
    pub value_loss: f32,
    /// Mean termination loss.
    pub termination_loss: f32,
    /// Entropy of the intra-option policies.
    pub entropy: f32,
    /// Gradient norm before clipping (mean).
    pub grad_norm: f32,
    /// Standard deviation of the rollout's advantages before they were
    /// normalised (the `adv_min_sd` floor binds where it is smaller;
    /// absent, read as 0, in metrics written before it was logged).
    #[serde(default)]
    pub adv_sd: f32,
    /// Mean absolute pre-squash goal mean over the rollout's navigation
    /// decisions, per coordinate (`tanh` of 2 is 0.96: beyond about 2
    /// the goal sits at the map's edge whatever the sample; absent, read
    /// as 0, in metrics written before it was logged).
    #[serde(default)]
    pub goal_mean_abs: f32,
    /// Epsilon at the end of the rollout.
    pub epsilon: f32,
    /// Seconds this update spent averaging gradients over the ranks of a
    /// data-parallel run, waiting for the slowest included (0 on one
    /// process; absent, read as 0, in metrics written before it was
    /// logged).
    #[serde(default)]
    pub grad_sync_seconds: f64,
    /// Floats in one gradient exchange (0 on one process; absent, read as
    /// 0, in metrics written before it was logged).
    #[serde(default)]
    pub grad_sync_floats: usize,
}

struct Slot<E> {
    env: E,
    runner: OptionRunner,
    option: Option<usize>,
    /// The episode it runs and the decisions applied since its reset
    /// (what a checkpoint needs to rebuild it).
    episode: u64,
    log: Vec<SlotAction>,
}

impl<E: PolicyEnv> Slot<E> {
    /// Resets to episode `i`.
    fn reset(&mut self, i: u64, episode: &dyn Fn(u64) -> E::Episode) -> Result<(), TrainError> {
        self.env.reset(&episode(i))?;
        self.option = None;
        self.episode = i;
        self.log.clear();
        Ok(())
    }

    /// Its place, for a checkpoint.
    fn state(&self) -> SlotState {
        SlotState {
            episode: self.episode,
            option: self.option,
            actions: self.log.clone(),
        }
    }

    /// Rebuilds `st`: a reset to its episode and its decisions replayed.
    fn rebuild(
        &mut self,
        st: &SlotState,
        episode: &dyn Fn(u64) -> E::Episode,
    ) -> Result<(), TrainError> {
        self.reset(st.episode, episode)?;
        for a in &st.actions {
            match a {
                SlotAction::Option { option, a } if *option < 2 => {
                    self.runner.run(&mut self.env, *option, a, |_, _| {});
                }
                SlotAction::Atomic(i) if *i < ATOMIC_ACTIONS => {
                    self.env.step(ATOMIC[*i]);
                }
                _ => {
                    return Err(TrainError::Checkpoint(format!(
                        "slots: a decision out of range ({a:?})"
                    )))
                }
            }
        }
        self.option = st.option;
        self.log = st.actions.clone();
        Ok(())
    }
}

/// A trainer's place between two updates.
#[derive(Clone)]
struct Boundary {
    counters: Counters,
    rng: Rng,
    slots: Vec<SlotState>,
}

/// What a stored decision did.
#[derive(Clone, Copy, Debug)]
enum Action {
    /// Option `option` with its pre-squash action `u` (look-around reads
    /// `u[0]`).
    Option {
        /// 0 navigate, 1 look around.
        option: usize,
        /// Pre-squash action.
        u: [f32; 2],
    },
    /// The atomic action `ATOMIC[i]`.
    Atomic(usize),
}

/// One stored decision: a macro-step, or an atomic step.
#[derive(Clone, Copy)]
struct Step {
    action: Action,
    /// Coverage gained.
    reward: f32,
    /// The episode ended with it.
    done: bool,
    /// Log-probability of the action under the rollout's policy.
    logp: f32,
    /// The exponent of `gamma` over it ([`crate::oc::Discount::duration`]).
    duration: f32,
}

impl Step {
    /// The option-critic's view of it (the atomic method's steps count as
    /// one option that never terminates).
    fn transition(&self) -> Transition {
        let option = match self.action {
            Action::Option { option, .. } => option,
            Action::Atomic(_) => NAVIGATE,
        };
        Transition {
            option,
            reward: self.reward,
            done: self.done,
            duration: self.duration,
        }
    }

    fn looked(&self) -> bool {
        matches!(self.action, Action::Option { option: LOOK, .. })
    }
}

/// A rollout, per environment, and what the update learns from it.
struct Rollout {
    /// `T + 1` states (the last to bootstrap).
    states: Vec<Vec<StateIn>>,
    /// Their RGB features.
    feats: Vec<Vec<Vec<f32>>>,
    /// `T` decisions.
    steps: Vec<Vec<Step>>,
    /// Final coverage of the episodes that ended.
    finished: Vec<f64>,
    /// Value targets, one per decision.
    targets: Vec<Vec<f32>>,
    /// Advantages, one per decision (normalised over the rollout by the
    /// update).
    advs: Vec<Vec<f32>>,
    /// Termination-loss coefficients (empty for a method without options).
    coefs: Vec<Vec<f32>>,
    /// `UpdateMetrics::goal_mean_abs`.
    goal_mean_abs: f32,
    /// `UpdateMetrics::epsilon`.
    epsilon: f32,
}

impl Rollout {
    fn new(e_n: usize, t_max: usize) -> Rollout {
        Rollout {
            states: vec![Vec::with_capacity(t_max + 1); e_n],
            feats: vec![Vec::with_capacity(t_max + 1); e_n],
            steps: vec![Vec::with_capacity(t_max); e_n],
            finished: Vec::new(),
            targets: Vec::new(),
            advs: Vec::new(),
            coefs: Vec::new(),
            goal_mean_abs: 0.0,
            epsilon: 0.0,
        }
    }
}

/// How a method decides and learns: its rollout and its mini-batch loss.
trait Learner<E: PolicyEnv> {
    /// Runs `macro_steps_per_update` decisions in every environment and
    /// computes their targets; `None` when `stop` was raised (nothing is
    /// learnt then).
    fn rollout(
        &self,
        t: &mut Trainer<E>,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<Rollout>, TrainError>;

    /// Forward and backward of the environments `group` of `r`; returns the
    /// loss parts (policy, value, termination, entropy).
    fn minibatch_loss(
        &self,
        t: &mut Trainer<E>,
        group: &[usize],
        r: &Rollout,
        grads: &mut Grads,
    ) -> Result<[f32; 4], TrainError>;
}

/// The option methods (`full`, `disabled`, `arbitrary`).
struct OptionLearner;

/// PPO over the atomic actions.
struct AtomicLearner;

/// The trainer: network, optimiser, environments and counters.
pub struct Trainer<E: PolicyEnv> {
    /// Settings.
    pub config: TrainConfig,
    /// The method.
    pub method: Method,
    /// The network.
    pub net: OptionCriticNet,
    /// Its parameters.
    pub store: ParamStore,
    /// Adam.
    pub opt: Adam,
    /// Sampling and episode order.
    pub rng: Rng,
    /// Progress of this rank (of the run, on one process).
    pub counters: Counters,
    /// Progress of the run over all ranks ([`Trainer::run_counters`]).
    run: Counters,
    /// The ranks of a data-parallel run ([`Single`] alone).
    comm: Box<dyn Collective>,
    slots: Vec<Slot<E>>,
    /// The environments a restored checkpoint recorded, rebuilt by the
    /// next [`Trainer::start`].
    resumed: Vec<SlotState>,
    /// The run's place when the rollout under way began (none between
    /// updates): a checkpoint taken mid-rollout (a stop) records it, so
    /// that the resumed run redoes the interrupted update from its start.
    boundary: Option<Boundary>,
    /// Buffers of the heads' passes, the RGB passes and the updates (one
    /// workspace per graph shape, so each reuses its own).
    ws: Workspace,
    ws_rgb: Workspace,
    ws_update: Workspace,
    ws_norm: Workspace,
}

impl<E: PolicyEnv> Trainer<E> {
    /// A new run: seeded network and optimiser over `envs`
    /// (`config.envs` of them).
    ///
    /// # Errors
    /// A bad configuration, or environments that do not fit it.
    pub fn new(
        config: TrainConfig,
        method: Method,
        envs: Vec<E>,
    ) -> Result<Trainer<E>, TrainError> {
        config.validate()?;
        if envs.len() != config.envs {
            return Err(TrainError::Mismatch(format!(
                "{} environments given, envs = {}",
                envs.len(),
                config.envs
            )));
        }
        let mut rng = Rng::new(config.seed);
        let mut store = ParamStore::new();
        let net = method.build_net(&mut store, config.net, &mut rng)?;
        let opt = Adam::new(AdamConfig {
            lr: config.lr,
            eps: config.adam_eps,
            ..AdamConfig::default()
        });
        let slots = envs
            .into_iter()
            .map(|env| Slot {
                env,
                runner: OptionRunner::new(
                    method,
                    &config.macros,
                    config.snap,
                    config.net.look_full_at,
                )
                .with_goals(config.goals),
                option: None,
                episode: 0,
                log: Vec::new(),
            })
            .collect();
        Ok(Trainer {
            config,
            method,
            net,
            store,
            opt,
            rng,
            counters: Counters::default(),
            run: Counters::default(),
            comm: Box::new(Single),
            slots,
            ws: Workspace::new(),
            ws_rgb: Workspace::new(),
            ws_update: Workspace::new(),
            ws_norm: Workspace::new(),
            resumed: Vec::new(),
            boundary: None,
        })
    }

    /// Makes this trainer one rank of a data-parallel run over `comm`:
    /// the parameters become rank 0's, and a rank other than 0 samples
    /// from a stream of its own. Every rank calls it right after
    /// [`Trainer::new`], before [`Trainer::restore`] and
    /// [`Trainer::start`]; a run of one rank is the run without it, bit
    /// for bit.
    pub fn distribute(&mut self, comm: Box<dyn Collective>) {
        collective::broadcast_store(&*comm, &mut self.store);
        let rank = comm.rank() as u64;
        if rank > 0 {
            self.rng = Rng::new(self.config.seed ^ rank.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        }
        self.comm = comm;
    }

    /// The ranks this trainer runs on.
    pub fn collective(&self) -> &dyn Collective {
        &*self.comm
    }

    /// The run's progress over all ranks, as of the last update (episodes
    /// and steps summed; equal to [`Trainer::counters`] on one process).
    pub fn run_counters(&self) -> Counters {
        if self.comm.size() == 1 {
            self.counters
        } else {
            self.run
        }
    }

    /// Whether `stop` is raised on any rank (every rank calls it at the
    /// same point, so all stop together).
    pub fn stopping(&self, stop: &AtomicBool) -> bool {
        let mine = stop.load(Ordering::SeqCst);
        if self.comm.size() == 1 {
            return mine;
        }
        let mut any = [f32::from(u8::from(mine))];
        self.comm.sum(&mut any);
        any[0] > 0.0
    }

    /// The index of the next episode to start: rank `r` of `n` takes
    /// `r, r + n, r + 2n, ...`, so the ranks' episodes are disjoint.
    fn next_episode(&mut self) -> u64 {
        let i = self.counters.started * self.comm.size() as u64 + self.comm.rank() as u64;
        self.counters.started += 1;
        i
    }

    /// Epsilon at the run's decision count (all ranks' decisions: each
    /// rank makes as many as the others).
    fn epsilon(&self) -> f32 {
        self.config
            .epsilon
            .at(self.counters.macro_steps * self.comm.size() as u64)
    }

    /// Starts an episode in every environment (episode indices from the
    /// counters). After [`Trainer::restore`] of a checkpoint that recorded
    /// the environments, each is rebuilt where it was instead (its episode
    /// reset and its decisions replayed), so the run goes on exactly as if
    /// never stopped; an older checkpoint's episodes start afresh.
    ///
    /// # Errors
    /// A reset failed, or the recorded environments do not fit.
    pub fn start(&mut self, episode: &dyn Fn(u64) -> E::Episode) -> Result<(), TrainError> {
        let resumed = std::mem::take(&mut self.resumed);
        if !resumed.is_empty() {
            if resumed.len() != self.slots.len() {
                return Err(TrainError::Checkpoint(format!(
                    "it recorded {} environments, envs = {}",
                    resumed.len(),
                    self.slots.len()
                )));
            }
            return self
                .slots
                .iter_mut()
                .zip(&resumed)
                .try_for_each(|(s, st)| s.rebuild(st, episode));
        }
        for k in 0..self.slots.len() {
            let i = self.next_episode();
            self.slots[k].reset(i, episode)?;
        }
        Ok(())
    }

    /// Observes every environment, computes the states' RGB features and
    /// `heads` on them, and appends the states to `r`; returns the heads.
    fn observe_into<H>(
        &mut self,
        r: &mut Rollout,
        heads: impl FnOnce(&mut Self, &[StateIn], &[Vec<f32>]) -> Result<Vec<H>, TrainError>,
    ) -> Result<Vec<H>, TrainError> {
        let nc = self.config.net;
        let obs: Vec<StateIn> = self
            .slots
            .par_iter_mut()
            .map(|s| observe_env(&mut s.env, &nc))
            .collect::<Result<_, _>>()?;
        let f = rgb_features_of(&self.net, &self.store, &mut self.ws_rgb, &obs)?;
        let h = heads(self, &obs, &f)?;
        let keep_rgb = self.net.trains_rgb();
        for (i, (mut o, fi)) in obs.into_iter().zip(f).enumerate() {
            // With ResNet18 fixed the update reads the RGB features, not the
            // image: the rollout keeps the 2 KB of features, not the 48 KB
            // of pixels.
            if !keep_rgb {
                o.rgb = Vec::new();
            }
            r.states[i].push(o);
            r.feats[i].push(fi);
        }
        Ok(h)
    }

    /// Records the end of a decision in environment `i`: counts it, and
    /// starts the next episode when this one ended.
    fn after_step(
        &mut self,
        i: usize,
        atomic_steps: usize,
        done: bool,
        coverage: f64,
        r: &mut Rollout,
        episode: &dyn Fn(u64) -> E::Episode,
    ) -> Result<(), TrainError> {
        self.counters.macro_steps += 1;
        self.counters.atomic_steps += atomic_steps as u64;
        if done {
            r.finished.push(coverage);
            self.counters.episodes += 1;
            let next = self.next_episode();
            self.slots[i].reset(next, episode)?;
        }
        Ok(())
    }

    /// Runs one rollout and one update. Returns the update's figures; stops
    /// early (without updating) when `stop` is raised.
    ///
    /// # Errors
    /// A failed reset, a network error, or a non-finite loss (nothing of
    /// the update is applied then).
    pub fn iterate(
        &mut self,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<UpdateMetrics>, TrainError> {
        match self.method.acting() {
            Acting::Options => self.iterate_with(&OptionLearner, episode, stop),
            Acting::Atomic => self.iterate_with(&AtomicLearner, episode, stop),
        }
    }

    fn iterate_with<L: Learner<E>>(
        &mut self,
        learner: &L,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<UpdateMetrics>, TrainError> {
        self.boundary = Some(Boundary {
            counters: self.counters,
            rng: self.rng.clone(),
            slots: self.slot_states(),
        });
        let Some(mut r) = learner.rollout(self, episode, stop)? else {
            return Ok(None);
        };
        let m = self.update(learner, &mut r)?;
        if self.config.norm_stats == NormStats::Rollout {
            self.refresh_norm(&r)?;
        }
        self.counters.updates += 1;
        self.boundary = None;
        let (mean_reward, look_fraction) = rollout_figures(&r.steps);
        let (finished, [mean_reward, look_fraction, goal_mean_abs]) =
            self.gather_run(r.finished, [mean_reward, look_fraction, r.goal_mean_abs])?;
        Ok(Some(UpdateMetrics {
            counters: self.run_counters(),
            finished_coverage: finished,
            mean_reward,
            look_fraction,
            goal_mean_abs,
            epsilon: r.epsilon,
            ..m
        }))
    }

    fn update<L: Learner<E>>(
        &mut self,
        learner: &L,
        r: &mut Rollout,
    ) -> Result<UpdateMetrics, TrainError> {
        let cfg = self.config;
        let e_n = r.states.len();
        let adv_sd =
            collective::normalise_advantages_over(&*self.comm, &mut r.advs, cfg.adv_min_sd);
        let mut order: Vec<usize> = (0..e_n).collect();
        let mut sums = [0.0f32; 5];
        let mut count = 0usize;
        let mut sync = std::time::Duration::ZERO;
        let mut floats = 0;
        let mut grads = Grads::new();
        for _ in 0..cfg.epochs {
            // A seeded shuffle of the environments into mini-batches.
            for k in (1..order.len()).rev() {
                order.swap(k, self.rng.below(k + 1));
            }
            let per = e_n.div_ceil(cfg.minibatches);
            for group in order.chunks(per) {
                grads.zero();
                let mut parts = learner.minibatch_loss(self, group, r, &mut grads)?;
                if self.comm.size() > 1 {
                    let t0 = std::time::Instant::now();
                    floats = collective::mean_gradients(&*self.comm, &mut grads, &mut parts)?;
                    sync += t0.elapsed();
                }
                let norm = clip_grad_norm(&mut grads, cfg.max_grad_norm);
                if !norm.is_finite() {
                    return Err(TrainError::NonFinite {
                        what: "gradient norm",
                        update: self.counters.updates,
                    });
                }
                self.opt.step(&mut self.store, &grads);
                for (s, v) in sums.iter_mut().zip(parts.iter().chain([norm].iter())) {
                    *s += v;
                }
                count += 1;
            }
        }
        let n = count.max(1) as f32;
        Ok(UpdateMetrics {
            policy_loss: sums[0] / n,
            value_loss: sums[1] / n,
            termination_loss: sums[2] / n,
            entropy: sums[3] / n,
            grad_norm: sums[4] / n,
            adv_sd,
            grad_sync_seconds: sync.as_secs_f64(),
            grad_sync_floats: floats,
            ..Default::default()
        })
    }

    /// Sets the map encoder's batch-norm statistics to those of the
    /// rollout's states (a training-mode pass without a tape, momentum 1).
    fn refresh_norm(&mut self, r: &Rollout) -> Result<(), TrainError> {
        let st: Vec<&StateIn> = r.states.iter().flatten().collect();
        let ft: Vec<&Vec<f32>> = r.feats.iter().flatten().collect();
        let (maps, _) = batch_inputs(&self.config.net, &st, &ft)?;
        let mut g = Graph::no_grad(&self.store, std::mem::take(&mut self.ws_norm));
        g.set_train(true).set_bn_momentum(1.0);
        let mv = g.input(maps);
        self.net.map_features(&mut g, mv)?;
        let mut updates = g.take_buffer_updates();
        self.ws_norm = g.into_workspace();
        collective::pool_norm_stats(&*self.comm, &self.store, &mut updates);
        self.store.apply_updates(updates);
        Ok(())
    }

    /// The run's state as safetensors bytes: parameters and batch-norm
    /// buffers under their names, Adam's moments as `adam.m.NAME` and
    /// `adam.v.NAME`, and in the header (`lexo.run`, JSON) the method, the
    /// configuration, the counters, Adam's step and the RNG state.
    ///
    /// # Errors
    /// Serialisation failed.
    ///
    /// In a data-parallel run every rank calls it at the same update; the
    /// counters are the run's, and every rank's own counters and sampling
    /// state go into the header beside them (all ranks get the same
    /// bytes, rank 0 writes them).
    pub fn checkpoint(&self) -> Result<Vec<u8>, TrainError> {
        let Boundary {
            counters,
            rng: own_rng,
            slots,
        } = self.place();
        let ranks: Vec<RankState> = if self.comm.size() == 1 {
            Vec::new()
        } else {
            let mine = RankState::of(counters, &own_rng, slots.clone());
            let json =
                serde_json::to_vec(&mine).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
            self.comm
                .all_gather(&json)
                .iter()
                .map(|b| {
                    serde_json::from_slice(b).map_err(|e| TrainError::Checkpoint(e.to_string()))
                })
                .collect::<Result<_, _>>()?
        };
        // The header's own stream is rank 0's, the same on every rank.
        let (rng, run, slots) = match ranks.first() {
            Some(r0) => (r0.rng()?, self.run, Vec::new()),
            None => (own_rng, counters, slots),
        };
        checkpoint::write(
            &self.store,
            &self.opt,
            &rng,
            self.method,
            self.config,
            run,
            ranks,
            slots,
        )
    }

    /// The run's counters as a checkpoint taken now records them: those
    /// of the rollout's start while one is under way (after a stop), where
    /// a resumed run goes on from.
    pub fn checkpoint_counters(&self) -> Counters {
        if self.comm.size() == 1 {
            self.place().counters
        } else {
            self.run
        }
    }

    /// This rank's place as a checkpoint records it: mid-rollout (after a
    /// stop) the rollout's start; restored but not yet started, the
    /// restored one; otherwise the present.
    fn place(&self) -> Boundary {
        match &self.boundary {
            Some(b) => b.clone(),
            None => Boundary {
                counters: self.counters,
                rng: self.rng.clone(),
                slots: if self.resumed.is_empty() {
                    self.slot_states()
                } else {
                    self.resumed.clone()
                },
            },
        }
    }

    /// Every environment's place ([`SlotState`]).
    fn slot_states(&self) -> Vec<SlotState> {
        self.slots.iter().map(Slot::state).collect()
    }

    /// Restores a [`Trainer::checkpoint`] of the same method and
    /// configuration; the next [`Trainer::start`] rebuilds the
    /// environments where it left them (a checkpoint without them starts
    /// new episodes; those under way were not counted).
    ///
    /// # Errors
    /// Unreadable bytes (naming the tensor), another method or
    /// configuration, or missing tensors.
    pub fn restore(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        let r = checkpoint::restore(
            bytes,
            self.method,
            &self.config,
            &mut self.store,
            self.opt.config,
        )?;
        let (size, rank) = (self.comm.size(), self.comm.rank());
        match (r.ranks.len(), size) {
            (0, 1) => {
                self.rng = r.rng;
                self.counters = r.counters;
                self.resumed = r.slots;
            }
            (0, _) => {
                return Err(TrainError::Checkpoint(format!(
                    "it was written by one process; resume it without --distributed, \
                     not on {size} ranks"
                )))
            }
            (n, _) if n != size => {
                return Err(TrainError::Checkpoint(format!(
                    "it was written by {n} ranks; resume it on {n} (mpirun -np {n}), not {size}"
                )))
            }
            _ => {
                let own = &r.ranks[rank];
                self.rng = own.rng()?;
                self.counters = own.counters;
                self.resumed = own.slots.clone();
            }
        }
        self.opt = r.opt;
        self.run = r.counters;
        Ok(())
    }

    /// All ranks' finished coverages (in rank order) and the mean over
    /// the ranks of each of `figures` (every rank made as many decisions);
    /// the run's counters, summed over the ranks, go into `run`.
    fn gather_run(
        &mut self,
        finished: Vec<f64>,
        mut figures: [f32; 3],
    ) -> Result<(Vec<f64>, [f32; 3]), TrainError> {
        if self.comm.size() == 1 {
            return Ok((finished, figures));
        }
        self.comm.sum(&mut figures);
        let inv = 1.0 / self.comm.size() as f32;
        figures.iter_mut().for_each(|f| *f *= inv);
        let bad = |e: serde_json::Error| TrainError::Mismatch(format!("a rank's figures: {e}"));
        let mine = serde_json::to_vec(&(self.counters, &finished)).map_err(bad)?;
        let mut run = Counters {
            updates: self.counters.updates,
            ..Counters::default()
        };
        let mut all = Vec::new();
        for b in self.comm.all_gather(&mine) {
            let (c, f): (Counters, Vec<f64>) = serde_json::from_slice(&b).map_err(bad)?;
            run.episodes += c.episodes;
            run.started += c.started;
            run.decisions += c.decisions;
            run.macro_steps += c.macro_steps;
            run.atomic_steps += c.atomic_steps;
            all.extend(f);
        }
        self.run = run;
        Ok((all, figures))
    }

    /// The environments (for evaluation and tests).
    pub fn envs(&self) -> impl Iterator<Item = &E> {
        self.slots.iter().map(|s| &s.env)
    }

    /// The macro-action settings.
    pub fn macro_config(&self) -> &MacroConfig {
        // `validate` and `new` guarantee at least one environment.
        self.slots[0].runner.macro_config()
    }
}

impl<E: PolicyEnv> Learner<E> for OptionLearner {
    fn rollout(
        &self,
        tr: &mut Trainer<E>,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<Rollout>, TrainError> {
        let t_max = tr.config.macro_steps_per_update;
        let e_n = tr.slots.len();
        let allowed = tr.method.allowed();
        let mut r = Rollout::new(e_n, t_max);
        let mut heads: Vec<Vec<HeadVals>> = vec![Vec::with_capacity(t_max + 1); e_n];
        for t in 0..=t_max {
            let h = tr.observe_into(&mut r, |tr, obs, f| {
                heads_of(&tr.net, &tr.store, &mut tr.ws, obs, f)
            })?;
            for (hs, hv) in heads.iter_mut().zip(&h) {
                hs.push(hv.clone());
            }
            if t == t_max {
                break;
            }
            if tr.stopping(stop) {
                return Ok(None);
            }
            // Decisions (Algorithm 1), in environment order for determinism.
            let mut actions = Vec::with_capacity(e_n);
            for (i, hv) in h.iter().enumerate() {
                let eps = tr.epsilon();
                let d = decide(hv, tr.slots[i].option, allowed, eps, false, &mut tr.rng);
                tr.counters.decisions += u64::from(d.chose);
                tr.slots[i].option = Some(d.option);
                actions.push(d);
            }
            let outcomes: Vec<(f64, usize, bool, f64)> = tr
                .slots
                .par_iter_mut()
                .zip(&actions)
                .map(|(s, d)| {
                    let mut coverage = 0.0;
                    let o = s.runner.run(&mut s.env, d.option, &d.a, |_, r| {
                        coverage = r.obs.coverage.ratio
                    });
                    s.log.push(SlotAction::Option {
                        option: d.option,
                        a: d.a.clone(),
                    });
                    (o.reward(), o.steps(), s.env.done(), coverage)
                })
                .collect();
            for (i, (d, &(reward, n_steps, done, coverage))) in
                actions.iter().zip(&outcomes).enumerate()
            {
                r.steps[i].push(Step {
                    action: Action::Option {
                        option: d.option,
                        u: d.u,
                    },
                    reward: reward as f32
                        - tr.config.step_cost * n_steps as f32
                        - tr.config.decision_cost,
                    done,
                    logp: d.logp,
                    duration: tr
                        .config
                        .discount
                        .duration(n_steps, tr.config.macros.max_steps),
                });
                tr.after_step(i, n_steps, done, coverage, &mut r, episode)?;
            }
        }
        let cfg = tr.config;
        for (h, steps) in heads.iter().zip(&r.steps) {
            let values: Vec<[f32; 2]> = h.iter().map(|h| h.values).collect();
            let betas: Vec<[f32; 2]> = h.iter().map(|h| h.betas).collect();
            let trs: Vec<Transition> = steps.iter().map(Step::transition).collect();
            r.targets.push(lambda_targets(
                &values,
                &betas,
                &trs,
                cfg.gamma,
                cfg.value_lambda,
                allowed,
            ));
            r.advs
                .push(advantages(&values, &betas, &trs, cfg.gamma, cfg.gae_tau));
            r.coefs
                .push(termination_coefs(&values, &trs, cfg.xi, allowed));
        }
        r.goal_mean_abs = goal_mean_abs(&heads, &r.steps);
        r.epsilon = tr.epsilon();
        Ok(Some(r))
    }

    fn minibatch_loss(
        &self,
        tr: &mut Trainer<E>,
        group: &[usize],
        r: &Rollout,
        grads: &mut Grads,
    ) -> Result<[f32; 4], TrainError> {
        let cfg = tr.config;
        let t1 = cfg.macro_steps_per_update + 1;
        let mut st = Vec::new();
        let mut ft = Vec::new();
        let (mut u_nav, mut u_look) = (Vec::new(), Vec::new());
        let (mut pick_now, mut pick_next) = (Vec::new(), Vec::new());
        let (mut logp_old, mut adv, mut tgt, mut coef) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut looks = 0usize;
        for (gi, &e) in group.iter().enumerate() {
            st.extend(r.states[e].iter());
            ft.extend(r.feats[e].iter());
            for t in 0..t1 {
                // The bootstrap state s_T has no action: zeros, unused.
                let (option, u) = match r.steps[e].get(t).map(|s| s.action) {
                    Some(Action::Option { option, u }) => (option, u),
                    _ => (NAVIGATE, [0.0; 2]),
                };
                let is_look = option == LOOK;
                u_nav.extend_from_slice(if is_look { &[0.0, 0.0] } else { &u });
                u_look.push(if is_look { u[0] } else { 0.0 });
            }
            for (t, s) in r.steps[e].iter().enumerate() {
                let row = gi * t1 + t;
                let option = s.transition().option;
                pick_now.push(row * 2 + option);
                // Both options' terminations at s_{t+1} (the paper sums the
                // termination gradient over the options).
                pick_next.extend([(row + 1) * 2, (row + 1) * 2 + 1]);
                logp_old.push(s.logp);
                looks += usize::from(s.looked());
            }
            adv.extend_from_slice(&r.advs[e]);
            tgt.extend_from_slice(&r.targets[e]);
            coef.extend_from_slice(&r.coefs[e]);
        }
        let m = st.len();
        let b = logp_old.len();
        let (maps, rgb) = batch_inputs(&cfg.net, &st, &ft)?;
        let mut g = Graph::new(&tr.store, std::mem::take(&mut tr.ws_update));
        let mv = g.input(maps);
        let rv = rgb_on_tape(&tr.net, &mut g, &st, rgb)?;
        let sv = state_input(&cfg.net, &st, false)?.map(|s| g.input(s));
        let o = tr.net.forward(&mut g, mv, rv, sv)?;
        let un = Tensor::new(&[m, 2], u_nav)?;
        let ul = Tensor::new(&[m, 1], u_look)?;
        let lp_nav = squashed_log_prob(&mut g, o.nav_mean, o.nav_log_std, &un)?;
        let lp_look = squashed_log_prob(&mut g, o.look_mean, o.look_log_std, &ul)?;
        let a = g.reshape(lp_nav, &[m, 1])?;
        let c = g.reshape(lp_look, &[m, 1])?;
        let lp = g.concat(&[a, c])?;
        let logp = g.take(lp, &pick_now)?;
        let v_now = g.take(o.values, &pick_now)?;
        let beta_next = g.take(o.betas, &pick_next)?;
        let l_pi = ppo_clip_loss(&mut g, logp, &logp_old, &adv, cfg.clip)?;
        let l_v = value_loss(&mut g, v_now, &tgt)?;
        let l_t = termination_loss(&mut g, beta_next, &coef)?;
        // State-independent standard deviations: the entropy of the
        // option taken, averaged over the transitions.
        let f_look = looks as f32 / b.max(1) as f32;
        let ent_nav = mean_row_entropy(&mut g, o.nav_log_std, m);
        let ent_look = mean_row_entropy(&mut g, o.look_log_std, m);
        let en = g.scale(ent_nav, 1.0 - f_look);
        let el = g.scale(ent_look, f_look);
        let ent = g.add(en, el)?;
        let wv = g.scale(l_v, cfg.value_coef);
        let wt = g.scale(l_t, cfg.termination_coef);
        let we = g.scale(ent, -cfg.entropy_coef);
        let s1 = g.add(l_pi, wv)?;
        let s2 = g.add(s1, wt)?;
        let mut total = g.add(s2, we)?;
        if cfg.goal_mean_reg > 0.0 {
            let sq = g.mul(o.nav_mean, o.nav_mean)?;
            let l_m = g.mean(sq);
            let wm = g.scale(l_m, cfg.goal_mean_reg);
            total = g.add(total, wm)?;
        }
        let parts = [
            g.value(l_pi).data()[0],
            g.value(l_v).data()[0],
            g.value(l_t).data()[0],
            g.value(ent).data()[0],
        ];
        tr.ws_update = backward_finite(g, total, grads, tr.counters.updates)?;
        Ok(parts)
    }
}

impl<E: PolicyEnv> Learner<E> for AtomicLearner {
    /// Every environment takes `macro_steps_per_update` atomic steps
    /// sampled from the categorical policy, each rewarded with its coverage
    /// increase; targets `r + gamma V(s')` and GAE advantages.
    fn rollout(
        &self,
        tr: &mut Trainer<E>,
        episode: &dyn Fn(u64) -> E::Episode,
        stop: &AtomicBool,
    ) -> Result<Option<Rollout>, TrainError> {
        let t_max = tr.config.macro_steps_per_update;
        let e_n = tr.slots.len();
        let mut r = Rollout::new(e_n, t_max);
        let mut values: Vec<Vec<f32>> = vec![Vec::with_capacity(t_max + 1); e_n];
        for t in 0..=t_max {
            let h = tr.observe_into(&mut r, |tr, obs, f| {
                atomic_heads_of(&tr.net, &tr.store, &mut tr.ws, obs, f)
            })?;
            for (vs, hv) in values.iter_mut().zip(&h) {
                vs.push(hv.0);
            }
            if t == t_max {
                break;
            }
            if tr.stopping(stop) {
                return Ok(None);
            }
            // Sampled in environment order for determinism.
            let actions: Vec<(usize, f32)> = h
                .iter()
                .map(|(_, logits)| sample_categorical(logits, false, &mut tr.rng))
                .collect();
            let outcomes: Vec<(f64, bool, f64)> = tr
                .slots
                .par_iter_mut()
                .zip(&actions)
                .map(|(s, &(a, _))| {
                    let res = s.env.step(ATOMIC[a]);
                    s.log.push(SlotAction::Atomic(a));
                    (res.reward, s.env.done(), res.obs.coverage.ratio)
                })
                .collect();
            for (i, (&(a, logp), &(reward, done, coverage))) in
                actions.iter().zip(&outcomes).enumerate()
            {
                r.steps[i].push(Step {
                    action: Action::Atomic(a),
                    reward: reward as f32 - tr.config.step_cost,
                    done,
                    logp,
                    // Every atomic step is a decision: `gamma` per step.
                    duration: 1.0,
                });
                tr.after_step(i, 1, done, coverage, &mut r, episode)?;
            }
        }
        let cfg = tr.config;
        for (v, steps) in values.iter().zip(&r.steps) {
            let rewards: Vec<(f32, bool)> = steps.iter().map(|s| (s.reward, s.done)).collect();
            let (mut targets, advs) = gae(v, &rewards, cfg.gamma, cfg.gae_tau);
            if cfg.value_lambda > 0.0 {
                // The same lambda-returns as the options', over one option
                // that never terminates.
                let vs: Vec<[f32; 2]> = v.iter().map(|&x| [x, x]).collect();
                let trs: Vec<Transition> = rewards
                    .iter()
                    .map(|&(reward, done)| Transition {
                        option: 0,
                        reward,
                        done,
                        duration: 1.0,
                    })
                    .collect();
                targets = lambda_targets(
                    &vs,
                    &vec![[0.0; 2]; vs.len()],
                    &trs,
                    cfg.gamma,
                    cfg.value_lambda,
                    [true, false],
                );
            }
            r.targets.push(targets);
            r.advs.push(advs);
        }
        Ok(Some(r))
    }

    fn minibatch_loss(
        &self,
        tr: &mut Trainer<E>,
        group: &[usize],
        r: &Rollout,
        grads: &mut Grads,
    ) -> Result<[f32; 4], TrainError> {
        let cfg = tr.config;
        let (mut st, mut ft) = (Vec::new(), Vec::new());
        let (mut actions, mut logp_old, mut adv, mut tgt) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &e in group {
            // The bootstrap state s_T only served the targets.
            for (t, s) in r.steps[e].iter().enumerate() {
                let Action::Atomic(a) = s.action else {
                    return Err(TrainError::Mismatch(
                        "an option step in an atomic rollout".into(),
                    ));
                };
                st.push(&r.states[e][t]);
                ft.push(&r.feats[e][t]);
                actions.push(a);
                logp_old.push(s.logp);
            }
            adv.extend_from_slice(&r.advs[e]);
            tgt.extend_from_slice(&r.targets[e]);
        }
        let b = st.len();
        let (maps, rgb) = batch_inputs(&cfg.net, &st, &ft)?;
        let state = state_input(&cfg.net, &st, true)?
            .ok_or_else(|| TrainError::Mismatch("the atomic network reads no state".into()))?;
        let mut g = Graph::new(&tr.store, std::mem::take(&mut tr.ws_update));
        let mv = g.input(maps);
        let rv = rgb_on_tape(&tr.net, &mut g, &st, rgb)?;
        let hv = g.input(state);
        let o = tr.net.forward_atomic(&mut g, mv, rv, hv)?;
        let logp = g.categorical_log_prob(o.logits, &actions)?;
        let l_pi = ppo_clip_loss(&mut g, logp, &logp_old, &adv, cfg.clip)?;
        let v = g.reshape(o.value, &[b])?;
        let l_v = value_loss(&mut g, v, &tgt)?;
        let h = g.categorical_entropy(o.logits)?;
        let hs = g.sum(h);
        let ent = g.scale(hs, 1.0 / b.max(1) as f32);
        let wv = g.scale(l_v, cfg.value_coef);
        let we = g.scale(ent, -cfg.entropy_coef);
        let s1 = g.add(l_pi, wv)?;
        let total = g.add(s1, we)?;
        let parts = [
            g.value(l_pi).data()[0],
            g.value(l_v).data()[0],
            0.0,
            g.value(ent).data()[0],
        ];
        tr.ws_update = backward_finite(g, total, grads, tr.counters.updates)?;
        Ok(parts)
    }
}

/// The RGB input of an update's forward: the rollout's features as
/// constants while ResNet18 is fixed, or with `rgb_trainable` its features
/// of the states' images computed on the tape, so that its parameters
/// get gradients.
fn rgb_on_tape(
    net: &OptionCriticNet,
    g: &mut Graph<'_>,
    states: &[&StateIn],
    features: Option<Tensor>,
) -> Result<Option<Var>, TrainError> {
    if !net.trains_rgb() {
        return Ok(features.map(|f| g.input(f)));
    }
    let side = net.config.rgb_input;
    let mut x = Vec::with_capacity(states.len() * 3 * side * side);
    for st in states {
        x.extend_from_slice(&st.rgb);
    }
    let xv = g.input(Tensor::new(&[states.len(), 3, side, side], x)?);
    Ok(Some(net.rgb_features(g, xv)?))
}

/// Mean reward per decision of a rollout and the fraction of its decisions
/// that looked around.
fn rollout_figures(steps: &[Vec<Step>]) -> (f32, f32) {
    let n = steps.iter().map(Vec::len).sum::<usize>().max(1) as f32;
    let all = || steps.iter().flatten();
    let reward: f32 = all().map(|s| s.reward).sum();
    let looks = all().filter(|s| s.looked()).count();
    (reward / n, looks as f32 / n)
}

/// Mean absolute pre-squash goal mean (per coordinate) over the
/// navigation decisions of a rollout; `heads[e][t]` is the state that
/// `steps[e][t]` was decided at. 0 without navigation decisions.
fn goal_mean_abs(heads: &[Vec<HeadVals>], steps: &[Vec<Step>]) -> f32 {
    let (mut sum, mut n) = (0.0f32, 0usize);
    for (h, s) in heads.iter().zip(steps) {
        for (hv, st) in h.iter().zip(s) {
            if matches!(
                st.action,
                Action::Option {
                    option: NAVIGATE,
                    ..
                }
            ) {
                sum += hv.nav.0.iter().map(|v| v.abs()).sum::<f32>();
                n += hv.nav.0.len();
            }
        }
    }
    if n == 0 {
        0.0
    } else {
        sum / n as f32
    }
}

/// Backward from the scalar loss `total` into `grads`, unless the loss is
/// not finite; returns the graph's workspace.
fn backward_finite(
    mut g: Graph<'_>,
    total: Var,
    grads: &mut Grads,
    update: u64,
) -> Result<Workspace, TrainError> {
    if !g.value(total).data()[0].is_finite() {
        return Err(TrainError::NonFinite {
            what: "loss",
            update,
        });
    }
    g.backward(total, grads)?;
    Ok(g.into_workspace())
}

/// Entropy of the Gaussian of each row of `log_std` (`[M, D]`), summed
/// over the dimensions and averaged over the rows.
fn mean_row_entropy(g: &mut Graph<'_>, log_std: Var, m: usize) -> Var {
    let h = g.gaussian_entropy(log_std);
    let s = g.sum(h);
    g.scale(s, 1.0 / m.max(1) as f32)
}
