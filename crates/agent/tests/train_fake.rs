//! PPO training of the option-critic on the physics-free fake environment:
//! the loop runs, episodes finish and restart, losses are finite, the
//! parameters move, and the same seed gives the same run bit for bit.

use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::Arc;

use agent::fake::{FakeEnv, FakeWorld};
use agent::oc::{Method, NetConfig, ThreadRanks, TrainConfig, Trainer, UpdateMetrics};
use agent::{Env, EnvConfig};
use sim::AgentPose;

fn env() -> FakeEnv {
    let world = FakeWorld::room(128, 60, 90, true, 20);
    let cfg = EnvConfig {
        max_steps: 120,
        ..Default::default()
    };
    let mut e = FakeEnv::new(cfg, world).expect("fake env");
    e.range_cells = 25.0;
    e
}

fn config() -> TrainConfig {
    TrainConfig {
        seed: 11,
        episodes: 4,
        envs: 2,
        macro_steps_per_update: 4,
        epochs: 2,
        minibatches: 2,
        lr: 1e-3,
        net: NetConfig {
            map_input: 128,
            map_channels: [4, 4, 8, 8, 8, 8, 8],
            map_hidden: 16,
            rgb: false,
            trunk: 16,
            ..NetConfig::default()
        },
        ..TrainConfig::default()
    }
}

/// Start poses spread over the first room, by episode index.
fn episode(envs: &FakeEnv) -> impl Fn(u64) -> AgentPose + '_ {
    move |i| {
        let (x, z) = envs
            .map()
            .geometry()
            .cell_centre(50 + (i as usize % 3) * 6, 40 + (i as usize % 5) * 4);
        AgentPose {
            x,
            z,
            yaw: i as f32 * 0.7,
        }
    }
}

/// A trainer of `method` over two fake environments.
fn trainer(method: Method) -> Trainer<FakeEnv> {
    Trainer::new(config(), method, vec![env(), env()]).expect("trainer")
}

fn run(method: Method, updates: usize) -> (Vec<UpdateMetrics>, Vec<u8>) {
    let probe = env();
    let ep = episode(&probe);
    let mut t = trainer(method);
    t.start(&ep).expect("start");
    let stop = AtomicBool::new(false);
    let mut out = Vec::new();
    for _ in 0..updates {
        out.push(
            t.iterate(&ep, &stop)
                .expect("iterate")
                .expect("not stopped"),
        );
    }
    (out, t.store.to_safetensors(None).expect("bytes"))
}

#[test]
fn trains_on_the_fake_environment_deterministically() {
    let before = {
        let mut store = nn::ParamStore::new();
        agent::oc::OptionCriticNet::new(&mut store, config().net, &mut nn::Rng::new(11))
            .expect("net");
        store.to_safetensors(None).expect("bytes")
    };
    let (m, after) = run(Method::Full, 5);
    assert_ne!(before, after, "the update changed nothing");
    let last = m.last().expect("metrics");
    assert_eq!(last.counters.updates, 5);
    assert_eq!(last.counters.macro_steps, 5 * 4 * 2);
    assert!(last.counters.decisions >= 2 && last.counters.decisions <= last.counters.macro_steps);
    let finished: usize = m.iter().map(|u| u.finished_coverage.len()).sum();
    assert_eq!(finished as u64, last.counters.episodes);
    assert!(
        last.counters.episodes >= 1,
        "120-step episodes over 40 macro-actions must end"
    );
    assert_eq!(last.counters.started, last.counters.episodes + 2);
    for u in &m {
        for v in [
            u.policy_loss,
            u.value_loss,
            u.termination_loss,
            u.entropy,
            u.grad_norm,
        ] {
            assert!(v.is_finite(), "{u:?}");
        }
        assert!(u.finished_coverage.iter().all(|c| (0.0..=1.0).contains(c)));
        assert!(u.mean_reward >= 0.0);
    }
    // Epsilon decays with the decision points (macro-steps), not with the
    // (fewer) option choices.
    for u in &m {
        assert_eq!(u.epsilon, config().epsilon.at(u.counters.macro_steps));
    }
    assert!(last.counters.decisions < last.counters.macro_steps);
    // With epsilon near 1 early on, both options are taken.
    assert!(m.iter().any(|u| u.look_fraction > 0.0) && m.iter().any(|u| u.look_fraction < 1.0));
    // Same seed, same run, bit for bit (rayon only runs the environments,
    // each on its own state).
    let (m2, after2) = run(Method::Full, 5);
    assert_eq!(after, after2);
    assert_eq!(m, m2);
}

#[test]
fn the_ablation_never_looks_around() {
    let (m, _) = run(Method::Disabled, 2);
    assert!(m.iter().all(|u| u.look_fraction == 0.0), "{m:?}");
}

#[test]
fn bad_config_values_name_their_key() {
    let mut c = config();
    c.minibatches = 3;
    let e = c.validate().expect_err("minibatches > envs");
    assert_eq!(e.key, "minibatches");
    let mut c = config();
    c.epsilon.start = 1.5;
    assert_eq!(c.validate().expect_err("epsilon").key, "epsilon.start");
    let mut c = config();
    c.net.map_input = 64;
    assert_eq!(c.validate().expect_err("map").key, "net.map_input");
    for v in [0.0, 1.2, f32::NAN] {
        let mut c = config();
        c.net.look_full_at = v;
        assert_eq!(c.validate().expect_err("look").key, "net.look_full_at");
    }
    // The [env] table: sensors, map and actions, named as in the file.
    let mut c = config();
    c.env.sensor.hfov_deg = 0.0;
    assert_eq!(c.validate().expect_err("hfov").key, "env.sensor.hfov_deg");
    let mut c = config();
    c.env.map.cell_m = -0.05;
    assert_eq!(c.validate().expect_err("cell").key, "env.map.cell_m");
    let mut c = config();
    c.env.map.size = 320;
    let e = c
        .validate()
        .expect_err("map size not a multiple of map_input");
    assert_eq!(e.key, "env.map.size");
    let mut c = config();
    c.env.actions.turn_rad = 0.0;
    assert_eq!(c.validate().expect_err("turn").key, "env.actions.turn_rad");
    let mut c = config();
    c.env.map.size = 256;
    c.env.sensor.hfov_deg = 60.0;
    c.validate()
        .expect("a smaller map and a narrower camera are fine");
    let r = Trainer::new(config(), Method::Full, vec![env()]);
    assert!(r.is_err(), "one environment for envs = 2");
}

#[test]
fn checkpoints_restore_the_whole_run_state() {
    let probe = env();
    let ep = episode(&probe);
    let stop = AtomicBool::new(false);
    let mut t = trainer(Method::Full);
    t.start(&ep).expect("start");
    for _ in 0..2 {
        t.iterate(&ep, &stop).expect("iterate");
    }
    let bytes = t.checkpoint().expect("checkpoint");
    let meta = agent::oc::read_checkpoint_meta(&bytes).expect("meta");
    assert_eq!(meta.counters, t.counters);
    assert!(meta.adam_t > 0);
    // A fresh trainer restored from it writes the same checkpoint.
    let mut r = trainer(Method::Full);
    r.restore(&bytes).expect("restore");
    assert_eq!(r.checkpoint().expect("again"), bytes);
    // It goes on training from there.
    r.start(&ep).expect("start");
    let m = r
        .iterate(&ep, &stop)
        .expect("iterate")
        .expect("not stopped");
    assert_eq!(m.counters.updates, 3);
    // Another method, or a truncated file, is refused with a reason.
    let mut d = trainer(Method::Disabled);
    let e = d.restore(&bytes).expect_err("other method");
    assert!(e.to_string().contains("method"), "{e}");
    let e = r.restore(&bytes[..bytes.len() / 3]).expect_err("truncated");
    assert!(!e.to_string().is_empty());
}

#[test]
fn the_atomic_baseline_takes_one_sampled_action_per_step_deterministically() {
    // 120-step episodes at 4 steps per update: 31 updates end the first two.
    let (m, after) = run(Method::Atomic, 31);
    let last = m.last().expect("metrics");
    assert_eq!(last.counters.macro_steps, 31 * 4 * 2);
    assert_eq!(last.counters.atomic_steps, last.counters.macro_steps);
    assert_eq!(last.counters.decisions, 0, "no option choices");
    assert_eq!(last.counters.episodes, 2, "both 120-step episodes ended");
    let finished: Vec<f64> = m.iter().flat_map(|u| u.finished_coverage.clone()).collect();
    assert_eq!(finished.len(), 2);
    assert!(
        finished.iter().all(|&c| c > 0.0 && c <= 1.0),
        "{finished:?}"
    );
    for u in &m {
        assert_eq!(u.look_fraction, 0.0);
        assert_eq!(u.termination_loss, 0.0);
        assert!(u.policy_loss.is_finite() && u.value_loss.is_finite());
        // Three actions: entropy between 0 and ln 3, near ln 3 at the start.
        assert!(u.entropy > 0.0 && u.entropy <= 3f32.ln() + 1e-5, "{u:?}");
    }
    assert!(m[0].entropy > 3f32.ln() - 0.01, "small initial logits");
    let before = {
        let mut store = nn::ParamStore::new();
        agent::oc::OptionCriticNet::new_atomic(&mut store, config().net, &mut nn::Rng::new(11))
            .expect("net");
        store.to_safetensors(None).expect("bytes")
    };
    assert_ne!(before, after, "the update changed nothing");
    let (m2, after2) = run(Method::Atomic, 31);
    assert_eq!(m, m2);
    assert_eq!(after, after2);
}

#[test]
fn a_trained_atomic_policy_runs_from_its_checkpoint_one_step_per_action() {
    let probe = env();
    let ep = episode(&probe);
    let stop = AtomicBool::new(false);
    let mut t = trainer(Method::Atomic);
    t.start(&ep).expect("start");
    t.iterate(&ep, &stop).expect("iterate");
    let bytes = t.checkpoint().expect("checkpoint");
    let mut policy = agent::oc::PolicyAgent::from_checkpoint(&bytes).expect("policy");
    assert_eq!(policy.method, Method::Atomic);
    for deterministic in [false, true] {
        policy.deterministic = deterministic;
        let mut e = env();
        e.reset(&ep(0)).expect("reset");
        let mut rec = agent::episode::Recorder::default();
        policy.run(&mut e, &mut rec, 5).expect("run");
        assert_eq!(e.steps(), 120, "runs to the budget");
        let r = rec.finish(
            &agent::fake::episode_info("atomic", "room", ep(0), 1.0, 5),
            e.map(),
            None,
            120,
        );
        assert_eq!(r.steps_taken, 120, "one record per atomic step");
        assert!(r.macros.is_empty(), "no macro-actions");
    }
    // An option-critic checkpoint is not an atomic one.
    let mut d = trainer(Method::Full);
    assert!(d.restore(&bytes).is_err());
}

/// One 120-step fake episode of `t`'s checkpoint as a policy (seed 5).
fn greedy_episode(
    t: &Trainer<FakeEnv>,
    ep: &impl Fn(u64) -> AgentPose,
    name: &str,
) -> agent::EpisodeRecord {
    let mut policy = agent::oc::PolicyAgent::from_checkpoint(&t.checkpoint().expect("checkpoint"))
        .expect("policy");
    let mut e = env();
    e.reset(&ep(0)).expect("reset");
    let mut rec = agent::episode::Recorder::default();
    policy.run(&mut e, &mut rec, 5).expect("run");
    rec.finish(
        &agent::fake::episode_info(name, "room", ep(0), 1.0, 5),
        e.map(),
        None,
        120,
    )
}

#[test]
fn a_greedy_option_policy_records_the_values_it_chose_on() {
    let probe = env();
    let ep = episode(&probe);
    let stop = AtomicBool::new(false);
    let mut t = trainer(Method::Full);
    t.start(&ep).expect("start");
    t.iterate(&ep, &stop).expect("iterate");
    let r = greedy_episode(&t, &ep, "full");
    assert!(!r.macros.is_empty());
    for m in &r.macros {
        let v = m.values.expect("every decision records its option values");
        assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
    }
    // The first option is the greedy argmax of the values recorded with it
    // (epsilon 0; later ones may be kept rather than chosen).
    let (first, v) = (&r.macros[0], r.macros[0].values.unwrap_or_default());
    assert_eq!(first.option, Some(u8::from(v[1] > v[0])), "{v:?}");
    // With one option allowed the values decide nothing: none recorded.
    let mut t = trainer(Method::Disabled);
    t.start(&ep).expect("start");
    let r = greedy_episode(&t, &ep, "disabled");
    assert!(!r.macros.is_empty() && r.macros.iter().all(|m| m.values.is_none()));
}

#[test]
fn a_non_finite_loss_stops_the_update_with_a_typed_error() {
    for method in [Method::Full, Method::Atomic] {
        let probe = env();
        let ep = episode(&probe);
        let stop = AtomicBool::new(false);
        let mut t = trainer(method);
        t.start(&ep).expect("start");
        // A diverged value head: every value (and so the loss) is NaN.
        let id = t.store.id("head.value.bias").expect("value bias");
        t.store.get_mut(id).data_mut()[0] = f32::NAN;
        let before = t.store.to_safetensors(None).expect("bytes");
        match t.iterate(&ep, &stop) {
            Err(agent::oc::TrainError::NonFinite { update, .. }) => assert_eq!(update, 0),
            other => panic!("{method:?}: expected a non-finite error, got {other:?}"),
        }
        assert_eq!(t.counters.updates, 0);
        assert_eq!(
            t.store.to_safetensors(None).expect("bytes"),
            before,
            "{method:?}: the failing mini-batch applied nothing"
        );
    }
}

#[test]
fn a_checkpoint_evaluates_with_the_macro_settings_it_was_trained_with() {
    let probe = env();
    let ep = episode(&probe);
    let longest = |t: &Trainer<FakeEnv>| {
        let r = greedy_episode(t, &ep, "disabled");
        r.macros
            .iter()
            .map(|m| m.steps)
            .max()
            .expect("macro-actions")
    };
    let mut t = trainer(Method::Disabled);
    t.start(&ep).expect("start");
    assert!(
        longest(&t) > 3,
        "the default cap (50) lets navigations run longer"
    );
    let mut cfg = config();
    cfg.macros.max_steps = 3;
    let mut t = Trainer::new(cfg, Method::Disabled, vec![env(), env()]).expect("trainer");
    assert_eq!(t.macro_config().max_steps, 3);
    t.start(&ep).expect("start");
    let policy = agent::oc::PolicyAgent::from_checkpoint(&t.checkpoint().expect("checkpoint"))
        .expect("policy");
    assert_eq!(policy.macros, cfg.macros);
    assert!(longest(&t) <= 3);
    // Where goals lie goes into the checkpoint and back out.
    assert_eq!(policy.goals, agent::oc::Goals::Frontier);
    let mut cfg = config();
    cfg.goals = agent::oc::Goals::Anywhere;
    let t = Trainer::new(cfg, Method::Full, vec![env(), env()]).expect("trainer");
    let policy = agent::oc::PolicyAgent::from_checkpoint(&t.checkpoint().expect("checkpoint"))
        .expect("policy");
    assert_eq!(policy.goals, agent::oc::Goals::Anywhere);
}

#[test]
fn configurations_from_before_the_macro_table_keep_the_frontier_seen_stop() {
    let new = TrainConfig::default();
    assert!(!new.macros.stop_when_explored);
    assert_eq!(new.snap, agent::oc::Snap::Cell);
    // A checkpoint header written before `macros` and `snap` existed.
    let mut v = serde_json::to_value(new).expect("json");
    let o = v.as_object_mut().expect("object");
    o.remove("macros");
    o.remove("snap");
    o.remove("goals");
    let old: TrainConfig = serde_json::from_value(v).expect("old config");
    assert_eq!(old.goals, agent::oc::Goals::Frontier);
    assert_eq!(old.macros, agent::MacroConfig::default());
    assert!(old.macros.stop_when_explored);
    assert_eq!(old.snap, agent::oc::Snap::Cell);
    assert_eq!(
        TrainConfig {
            macros: new.macros,
            ..old
        },
        new
    );
}

/// `goal_mean_reg` pulls a goal whose pre-squash mean sits out at 2.5
/// (where `tanh` is 0.99: the map's edge whatever the sample) back toward
/// the centre, and `goal_mean_abs` reports the pre-squash mean the
/// rollout's navigations were sampled around.
#[test]
fn the_goal_mean_penalty_pulls_an_edge_goal_back_and_is_logged() {
    let probe = env();
    let ep = episode(&probe);
    let stop = AtomicBool::new(false);
    let goal_means = |reg: f32| -> Vec<f32> {
        let c = TrainConfig {
            lr: 0.01,
            goal_mean_reg: reg,
            ..config()
        };
        let mut t = Trainer::new(c, Method::Arbitrary, vec![env(), env()]).expect("trainer");
        let id = t.store.id("head.nav_mean.bias").expect("goal mean bias");
        t.store.get_mut(id).data_mut().fill(2.5);
        t.start(&ep).expect("start");
        (0..5)
            .map(|_| {
                t.iterate(&ep, &stop)
                    .expect("iterate")
                    .expect("not stopped")
                    .goal_mean_abs
            })
            .collect()
    };
    let free = goal_means(0.0);
    let held = goal_means(10.0);
    // The first rollout runs on the parameters as set: the bias plus the
    // heads' small initial weights.
    for m in [&free, &held] {
        assert!((m[0] - 2.5).abs() < 0.1, "{m:?}");
    }
    // Without the penalty nothing pulls the mean in (the fake room's
    // rewards do not, in 5 updates); with it, it is further in at every
    // later update, and well inside at the end (Adam's momentum may
    // carry it past its minimum and back).
    assert!((1..5).all(|k| held[k] < free[k]), "{held:?} vs {free:?}");
    assert!(held[4] < free[4] - 0.5, "{held:?} vs {free:?}");
}

/// The map encoder's batch-norm statistics taken from the rollouts make its
/// features follow the map; frozen at mean 0 and variance 1 they hardly
/// move (the issue this setting fixes). Same seed, same states.
#[test]
fn batch_norm_statistics_from_the_rollouts_make_the_features_follow_the_map() {
    use agent::oc::NormStats;
    let probe_env = env();
    let ep = episode(&probe_env);
    let spread = |norm_stats: NormStats| {
        let mut cfg = TrainConfig {
            norm_stats,
            ..config()
        };
        // The value's spread along one episode then comes from the map
        // alone (the time left would move it whatever the map did).
        cfg.net.state_inputs = false;
        let mut t = Trainer::new(cfg, Method::Full, vec![env(), env()]).expect("trainer");
        t.start(&ep).expect("start");
        let stop = AtomicBool::new(false);
        for _ in 0..3 {
            t.iterate(&ep, &stop).expect("iterate");
        }
        let policy = agent::oc::PolicyAgent::from_checkpoint(&t.checkpoint().expect("checkpoint"))
            .expect("policy");
        // States along one episode of the frontier agent.
        let mut e = env();
        e.reset(&ep(1)).expect("reset");
        let mut states = Vec::new();
        let mut rec = agent::Recorder::default();
        agent::run_frontier(
            &mut e,
            &agent::MacroConfig::default(),
            &mut rec,
            |e, _, _| {
                if e.steps() % 10 == 0 {
                    states.push(policy.observe(e).expect("observe"));
                }
            },
        );
        policy.probe(&states).expect("probe")
    };
    let rollout = spread(NormStats::Rollout);
    let frozen = spread(NormStats::Frozen);
    assert!(rollout.states >= 5);
    assert!(
        rollout.map_spread.median > 10.0 * frozen.map_spread.median,
        "rollout {:?} vs frozen {:?}",
        rollout.map_spread,
        frozen.map_spread
    );
    assert!(rollout.value_sd[0] > 10.0 * frozen.value_sd[0]);
}

/// A checkpoint of the first layout (no `state_inputs`, no `look_full_at`
/// and, before checksums, no checksum) reads as the network it was: a
/// trunk without the agent's state and angles scaled to a full turn at 1.
#[test]
fn a_first_layout_checkpoint_reads_as_the_network_it_was() {
    let probe = env();
    let ep = episode(&probe);
    let stop = AtomicBool::new(false);
    let mut cfg = config();
    cfg.net.state_inputs = false;
    cfg.net.look_full_at = 1.0;
    let mut t = Trainer::new(cfg, Method::Full, vec![env(), env()]).expect("trainer");
    t.start(&ep).expect("start");
    t.iterate(&ep, &stop).expect("iterate");
    let bytes = t.checkpoint().expect("checkpoint");
    // The same bytes with the header as layout 1 wrote it.
    let old = rewrite_run(&bytes, |run| {
        run["format"] = 1.into();
        let o = run.as_object_mut().expect("object");
        o.remove("checksum");
        let net = o["config"]["net"].as_object_mut().expect("net");
        net.remove("state_inputs");
        net.remove("look_full_at");
    });
    let meta = agent::oc::read_checkpoint_meta(&old).expect("layout 1 reads");
    assert_eq!((meta.format, meta.config.net), (1, cfg.net));
    // It acts and restores; the current defaults would not fit its trunk.
    agent::oc::PolicyAgent::from_checkpoint(&old).expect("acts");
    let mut r = Trainer::new(cfg, Method::Full, vec![env(), env()]).expect("trainer");
    r.restore(&old).expect("restores");
    let mut d = trainer(Method::Full);
    let e = d.restore(&old).expect_err("other network");
    assert!(!e.to_string().is_empty());
    // A layout from the future is refused, by name.
    let future = rewrite_run(&old, |run| run["format"] = 9.into());
    let e = agent::oc::read_checkpoint_meta(&future).expect_err("future");
    assert!(e.to_string().contains("newer"), "{e}");
}

/// Checkpoint bytes with their `lexo.run` header entry edited.
fn rewrite_run(bytes: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let mut header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + n]).expect("header json");
    let run = header["__metadata__"]["lexo.run"].as_str().expect("run");
    let mut run: serde_json::Value = serde_json::from_str(run).expect("run json");
    edit(&mut run);
    header["__metadata__"]["lexo.run"] = run.to_string().into();
    let mut h = serde_json::to_vec(&header).expect("header");
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&bytes[8 + n..]);
    out
}

/// `discount = "time"` reaches the targets: the same first rollout (same
/// seed, same parameters) gives another value loss than per-decision
/// discounting, since the fake room's macro-steps are shorter than the cap;
/// and the same config twice gives the same loss.
#[test]
fn time_discounting_changes_the_targets_of_the_same_rollout() {
    use agent::oc::Discount;
    let probe = env();
    let ep = episode(&probe);
    let stop = AtomicBool::new(false);
    let first = |discount: Discount| {
        let c = TrainConfig {
            discount,
            ..config()
        };
        let mut t = Trainer::new(c, Method::Full, vec![env(), env()]).expect("trainer");
        t.start(&ep).expect("start");
        let m = t
            .iterate(&ep, &stop)
            .expect("iterate")
            .expect("not stopped");
        (m.value_loss, m.mean_reward)
    };
    let (v_dec, r_dec) = first(Discount::Decision);
    let (v_time, r_time) = first(Discount::Time);
    assert_eq!(r_dec, r_time, "same rollout");
    assert_ne!(v_dec, v_time, "the discount did not reach the targets");
    assert_eq!(first(Discount::Time).0, v_time);
}

/// What one rank of a data-parallel run ends with.
struct RankRun {
    metrics: Vec<UpdateMetrics>,
    params: Vec<u8>,
    checkpoint: Vec<u8>,
}

/// `updates` updates of `full` on `size` ranks, each a thread with its
/// own two fake environments.
fn run_on_ranks(size: usize, updates: usize) -> Vec<RankRun> {
    let hs: Vec<_> = ThreadRanks::group(size)
        .into_iter()
        .map(|c| {
            std::thread::spawn(move || {
                let probe = env();
                let ep = episode(&probe);
                let mut t = trainer(Method::Full);
                t.distribute(Box::new(c));
                t.start(&ep).expect("start");
                let stop = AtomicBool::new(false);
                let metrics = (0..updates)
                    .map(|_| {
                        t.iterate(&ep, &stop)
                            .expect("iterate")
                            .expect("not stopped")
                    })
                    .collect();
                RankRun {
                    metrics,
                    params: t.store.to_safetensors(None).expect("bytes"),
                    checkpoint: t.checkpoint().expect("checkpoint"),
                }
            })
        })
        .collect();
    hs.into_iter().map(|h| h.join().expect("rank")).collect()
}

#[test]
fn data_parallel_ranks_keep_one_network_and_count_the_whole_run() {
    // One rank is the plain run, bit for bit.
    let (m1, p1) = run(Method::Full, 3);
    let one = run_on_ranks(1, 3);
    assert_eq!(one[0].metrics, m1);
    assert!(one[0].params == p1, "one rank is not the plain run");
    // Two ranks: the same parameters on both after every update's Adam
    // steps, trained on both ranks' episodes (so not the one-rank run's).
    let two = run_on_ranks(2, 3);
    assert!(
        two[0].params == two[1].params,
        "the ranks' networks diverged"
    );
    assert!(two[0].params != p1, "rank 1's episodes changed nothing");
    // The same figures on both ranks, but for the time each waited.
    let untimed = |m: &[UpdateMetrics]| -> Vec<UpdateMetrics> {
        m.iter()
            .map(|u| UpdateMetrics {
                grad_sync_seconds: 0.0,
                ..u.clone()
            })
            .collect()
    };
    assert_eq!(untimed(&two[0].metrics), untimed(&two[1].metrics));
    assert!(two[0].metrics.iter().all(|u| u.grad_sync_floats > 0));
    assert!(
        two[0].checkpoint == two[1].checkpoint,
        "the ranks' checkpoints differ"
    );
    let last = two[0].metrics.last().expect("metrics");
    let single = m1.last().expect("metrics");
    assert_eq!(last.counters.updates, 3);
    assert_eq!(last.counters.macro_steps, 2 * single.counters.macro_steps);
    let finished: usize = two[0]
        .metrics
        .iter()
        .map(|u| u.finished_coverage.len())
        .sum();
    assert_eq!(finished as u64, last.counters.episodes);
    assert_eq!(last.counters.started, last.counters.episodes + 2 * 2);
    // Epsilon follows the run's decisions, both ranks' together.
    for u in &two[0].metrics {
        assert_eq!(u.epsilon, config().epsilon.at(u.counters.macro_steps));
    }
    // The checkpoint carries each rank's place: it resumes on two ranks,
    // writing the same checkpoint again, and is refused on one.
    let meta = agent::oc::read_checkpoint_meta(&two[0].checkpoint).expect("meta");
    assert_eq!(meta.ranks.len(), 2);
    assert_eq!(meta.counters, last.counters);
    let bytes = two[0].checkpoint.clone();
    let again: Vec<Vec<u8>> = ThreadRanks::group(2)
        .into_iter()
        .map(|c| {
            let b = bytes.clone();
            std::thread::spawn(move || {
                let mut t = trainer(Method::Full);
                t.distribute(Box::new(c));
                t.restore(&b).expect("restore on two ranks");
                t.checkpoint().expect("checkpoint")
            })
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|h| h.join().expect("rank"))
        .collect();
    assert!(
        again.iter().all(|b| *b == bytes),
        "a resumed rank wrote another checkpoint"
    );
    let e = trainer(Method::Full)
        .restore(&bytes)
        .expect_err("two ranks' checkpoint on one process");
    assert!(e.to_string().contains("2 ranks"), "{e}");
}

/// The first update of `full` with `cfg` over two fake environments.
fn first_update(cfg: TrainConfig) -> UpdateMetrics {
    first_update_of(Method::Full, cfg)
}

/// The first update of `method` with `cfg` over two fake environments.
fn first_update_of(method: Method, cfg: TrainConfig) -> UpdateMetrics {
    let probe = env();
    let ep = episode(&probe);
    let mut t = Trainer::new(cfg, method, vec![env(), env()]).expect("trainer");
    t.start(&ep).expect("start");
    t.iterate(&ep, &AtomicBool::new(false))
        .expect("iterate")
        .expect("not stopped")
}

#[test]
fn a_step_cost_charges_every_step_of_the_first_rollout() {
    // Before any update both runs decide alike, so the first rollout is
    // the same one: its mean reward drops by the cost times the steps per
    // decision, exactly as charged.
    let first = |cost: f32| {
        first_update(TrainConfig {
            step_cost: cost,
            ..config()
        })
    };
    let (free, charged) = (first(0.0), first(1e-3));
    assert_eq!(free.counters, charged.counters, "the same rollout");
    let per_decision = free.counters.atomic_steps as f32 / free.counters.macro_steps as f32;
    let want = free.mean_reward - 1e-3 * per_decision;
    assert!(
        (charged.mean_reward - want).abs() < 1e-6,
        "{} vs {want}",
        charged.mean_reward
    );
    assert_ne!(free.policy_loss, charged.policy_loss);
    // A cost per decision: the same rollout, its mean reward less the cost.
    let per_decision = first_update(TrainConfig {
        decision_cost: 2e-3,
        ..config()
    });
    assert_eq!(free.counters, per_decision.counters, "the same rollout");
    assert!(
        (per_decision.mean_reward - (free.mean_reward - 2e-3)).abs() < 1e-6,
        "{} vs {}",
        per_decision.mean_reward,
        free.mean_reward - 2e-3
    );
    let e = TrainConfig {
        decision_cost: f32::NAN,
        ..config()
    }
    .validate()
    .expect_err("NaN");
    assert!(e.to_string().contains("decision_cost"), "{e}");
    let bad = TrainConfig {
        step_cost: -1.0,
        ..config()
    };
    let e = bad.validate().expect_err("a negative cost");
    assert!(e.to_string().contains("step_cost"), "{e}");
}

#[test]
fn value_lambda_changes_the_value_targets_and_only_them_on_the_first_rollout() {
    // The first rollout is the same one whatever lambda is (nothing has
    // been learned yet); lambda moves the value targets, so the value
    // loss of the first update differs, and 0 is the default's bits.
    let first = |lambda: f32| {
        first_update(TrainConfig {
            value_lambda: lambda,
            ..config()
        })
    };
    let (zero, default, mixed) = (first(0.0), first(config().value_lambda), first(0.95));
    assert_eq!(zero.value_loss.to_bits(), default.value_loss.to_bits());
    assert_eq!(zero.counters, mixed.counters, "the same rollout");
    assert_eq!(zero.mean_reward, mixed.mean_reward);
    assert_ne!(zero.value_loss, mixed.value_loss);
    // The atomic baseline's targets too.
    let atomic = |lambda: f32| {
        first_update_of(
            Method::Atomic,
            TrainConfig {
                value_lambda: lambda,
                ..config()
            },
        )
    };
    let (zero, mixed) = (atomic(0.0), atomic(0.95));
    assert_eq!(zero.counters, mixed.counters, "the same rollout");
    assert_ne!(zero.value_loss, mixed.value_loss);
    let bad = TrainConfig {
        value_lambda: 1.5,
        ..config()
    };
    let e = bad.validate().expect_err("lambda above 1");
    assert!(e.to_string().contains("value_lambda"), "{e}");
}

/// A fake environment that raises a stop flag once the shared countdown of
/// atomic steps runs out: a stop at a chosen point inside a rollout.
struct StopAt {
    inner: FakeEnv,
    countdown: Arc<AtomicI64>,
    flag: Arc<AtomicBool>,
}

impl Env for StopAt {
    type Episode = AgentPose;
    fn reset(&mut self, e: &AgentPose) -> Result<agent::Obs, agent::EnvError> {
        self.inner.reset(e)
    }
    fn step(&mut self, a: sim::Action) -> agent::StepResult {
        if self.countdown.fetch_sub(1, Ordering::SeqCst) == 1 {
            self.flag.store(true, Ordering::SeqCst);
        }
        self.inner.step(a)
    }
    fn map(&self) -> &mapping::MapState {
        self.inner.map()
    }
    fn map_mut(&mut self) -> &mut mapping::MapState {
        self.inner.map_mut()
    }
    fn pose(&self) -> AgentPose {
        self.inner.pose()
    }
    fn steps(&self) -> usize {
        self.inner.steps()
    }
    fn config(&self) -> &EnvConfig {
        self.inner.config()
    }
}

impl agent::oc::PolicyEnv for StopAt {
    fn rgb_chw(&mut self, side: usize, out: &mut [f32]) -> bool {
        self.inner.rgb_chw(side, out)
    }
}

/// A `full` trainer over two [`StopAt`] environments sharing `countdown`
/// and `flag`.
fn stoppable(countdown: &Arc<AtomicI64>, flag: &Arc<AtomicBool>) -> Trainer<StopAt> {
    let envs = (0..2)
        .map(|_| StopAt {
            inner: env(),
            countdown: countdown.clone(),
            flag: flag.clone(),
        })
        .collect();
    Trainer::new(config(), Method::Full, envs).expect("trainer")
}

/// The metrics without the wall-clock field.
fn timeless(mut m: UpdateMetrics) -> UpdateMetrics {
    m.grad_sync_seconds = 0.0;
    m
}

#[test]
fn a_run_stopped_anywhere_and_resumed_is_the_uninterrupted_run_bit_for_bit() {
    const N: usize = 9;
    let probe = env();
    let ep = episode(&probe);
    let never = || Arc::new(AtomicI64::new(i64::MAX));
    let go = |t: &mut Trainer<StopAt>, flag: &AtomicBool, k: usize| -> Vec<UpdateMetrics> {
        (0..k)
            .map(|_| timeless(t.iterate(&ep, flag).expect("iterate").expect("not stopped")))
            .collect()
    };
    // The run never stopped.
    let flag = Arc::new(AtomicBool::new(false));
    let mut a = stoppable(&never(), &flag);
    a.start(&ep).expect("start");
    let whole = go(&mut a, &flag, N);
    let end = a.checkpoint().expect("checkpoint");
    assert!(
        whole[N - 1].counters.episodes >= 2,
        "episodes end and restart inside the run: {:?}",
        whole[N - 1].counters
    );
    // Resumes `bytes` (written after `done` updates) and runs to N.
    let resume = |bytes: &[u8], done: usize| {
        let flag = Arc::new(AtomicBool::new(false));
        let mut r = stoppable(&never(), &flag);
        r.restore(bytes).expect("restore");
        r.start(&ep).expect("start");
        let rest = go(&mut r, &flag, N - done);
        assert_eq!(
            rest,
            whole[done..],
            "metrics after resuming at update {done}"
        );
        assert!(
            r.checkpoint().expect("checkpoint") == end,
            "final checkpoint after resuming at update {done}"
        );
    };
    // 1. Just after a checkpoint (update 5).
    let flag = Arc::new(AtomicBool::new(false));
    let mut b = stoppable(&never(), &flag);
    b.start(&ep).expect("start");
    go(&mut b, &flag, 5);
    resume(&b.checkpoint().expect("checkpoint"), 5);
    // 2. Killed mid-update: the work after the last checkpoint (update 3)
    // is lost, and the run goes on from that checkpoint.
    let flag = Arc::new(AtomicBool::new(false));
    let mut c = stoppable(&never(), &flag);
    c.start(&ep).expect("start");
    go(&mut c, &flag, 3);
    let at3 = c.checkpoint().expect("checkpoint");
    go(&mut c, &flag, 2);
    drop(c);
    resume(&at3, 3);
    // 3. Stopped mid-rollout: 30 atomic steps into update 7 the flag is
    // raised, the rollout is abandoned, and its checkpoint is the place
    // where the rollout began.
    let (countdown, flag) = (never(), Arc::new(AtomicBool::new(false)));
    let mut d = stoppable(&countdown, &flag);
    d.start(&ep).expect("start");
    go(&mut d, &flag, 6);
    let before = d.counters;
    countdown.store(30, Ordering::SeqCst);
    assert!(d.iterate(&ep, &flag).expect("iterate").is_none(), "stopped");
    assert!(
        d.counters.macro_steps > before.macro_steps,
        "the stop came after some decisions of the rollout"
    );
    let mid = d.checkpoint().expect("checkpoint");
    assert_eq!(
        agent::oc::read_checkpoint_meta(&mid)
            .expect("meta")
            .counters,
        before
    );
    resume(&mid, 6);
}
