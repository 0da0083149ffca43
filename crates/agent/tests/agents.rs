//! The macro layer and the frontier agent on the fake environment (exact
//! geometry, no physics) and on a simulated scene.

use std::f32::consts::TAU;
use std::path::Path;
use std::sync::Arc;

use agent::fake::{FakeEnv, FakeWorld};
use agent::{
    run_frontier, run_frontier_with, Env, EnvConfig, Episode, ExploreEnv, FrontierConfig,
    MacroAction, MacroConfig, MacroRunner, MacroStatus, Recorder,
};
use mapping::Layer;
use sim::dataset::SceneAsset;
use sim::floorplan::{extrude, FloorPlanOptions, OccupancyGrid};
use sim::{AgentPose, AgentSpec, Footprint};

fn cfg(max_steps: usize) -> EnvConfig {
    EnvConfig {
        max_steps,
        ..Default::default()
    }
}

fn two_rooms(max_steps: usize) -> FakeEnv {
    let world = FakeWorld::room(128, 60, 90, true, 20);
    let mut env = FakeEnv::new(cfg(max_steps), world).expect("fake env");
    env.range_cells = 30.0;
    env
}

/// Centre of map cell (r, c) in the fake world (map centred on the grid).
fn at(env: &FakeEnv, r: usize, c: usize, yaw: f32) -> AgentPose {
    let (x, z) = env.map().geometry().cell_centre(r, c);
    AgentPose { x, z, yaw }
}

/// No decision is free: an option that would move nothing (a look-around
/// of no angle, a navigation to the cell the agent stands on) costs one
/// turn step, and one step only.
#[test]
fn an_option_that_moves_nothing_still_costs_a_step() {
    use agent::oc::{Method, OptionRunner, Snap, LOOK, NAVIGATE};
    let mut env = two_rooms(1000);
    let start = at(&env, 64, 45, 0.0);
    env.reset(&start).expect("reset");
    let mut runner = OptionRunner::new(Method::Full, &MacroConfig::default(), Snap::Cell, 1.0);
    let o = runner.run(&mut env, LOOK, &[0.0], |_, _| {});
    assert_eq!(o.action, MacroAction::Rotate { angle_rad: 0.0 });
    assert_eq!((o.outcome.steps, o.steps(), env.steps()), (0, 1, 1));
    assert_eq!(o.then.len(), 1, "one charged turn");
    assert!(
        (env.pose().yaw - 10f32.to_radians()).abs() < 1e-4,
        "one turn step"
    );
    let o = runner.run(&mut env, LOOK, &[0.5], |_, _| {});
    assert!(
        o.steps() > 1 && o.then.is_empty(),
        "a real look-around is not charged"
    );
    let before = env.steps();
    // The map's centre is the start cell: a goal there is reached at once.
    let o = runner.run(&mut env, NAVIGATE, &[0.0, 0.0], |_, _| {});
    assert!(o.steps() >= 1 && env.steps() > before);
}

/// The paper's "50 steps for all macro-actions": with `fixed_steps` every
/// decision, navigation or look-around, however early its own macro-action
/// ends, takes exactly the cap (until the episode's budget runs out).
#[test]
fn fixed_length_decisions_take_exactly_the_cap() {
    use agent::oc::{Method, OptionRunner, Snap, LOOK, NAVIGATE};
    let mut env = two_rooms(420);
    env.reset(&at(&env, 64, 45, 0.0)).expect("reset");
    let macros = MacroConfig {
        fixed_steps: true,
        ..MacroConfig::default()
    };
    let mut runner = OptionRunner::new(Method::Full, &macros, Snap::Cell, 1.0);
    let decisions: [(usize, &[f32]); 9] = [
        (LOOK, &[0.0]),
        (NAVIGATE, &[0.0, 0.0]),
        (NAVIGATE, &[0.9, -0.9]),
        (LOOK, &[0.3]),
        (NAVIGATE, &[-0.5, 0.5]),
        (NAVIGATE, &[0.0, 0.0]),
        (LOOK, &[-1.0]),
        (NAVIGATE, &[0.2, 0.7]),
        (NAVIGATE, &[0.1, 0.1]),
    ];
    for (k, (w, a)) in decisions.into_iter().enumerate() {
        let before = env.steps();
        let o = runner.run(&mut env, w, a, |_, _| {});
        assert_eq!(o.steps(), env.steps() - before);
        if k < 8 {
            assert_eq!(
                o.steps(),
                50,
                "decision {k}: {:?} then {:?}",
                o.action,
                o.then
            );
        } else {
            assert_eq!(env.steps(), 420, "the last one ends with the budget");
        }
    }
}

#[test]
fn rotation_takes_one_turn_per_ten_degrees_and_respects_the_cap() {
    let mut env = two_rooms(1000);
    let start = at(&env, 64, 45, 0.0);
    env.reset(&start).expect("reset");
    let mut runner = MacroRunner::new(MacroConfig::default());
    let o = runner.run(&mut env, MacroAction::Rotate { angle_rad: TAU }, |_, _| {});
    assert_eq!((o.status, o.steps), (MacroStatus::Done, 36));
    assert!(
        (env.pose().yaw - 0.0).abs() < 1e-4 || (env.pose().yaw - TAU).abs() < 1e-4,
        "a full turn: yaw {}",
        env.pose().yaw
    );
    let o = runner.run(
        &mut env,
        MacroAction::Rotate {
            angle_rad: -2.0 * TAU,
        },
        |_, _| {},
    );
    assert_eq!((o.status, o.steps), (MacroStatus::StepCap, 50));
}

#[test]
fn the_episode_budget_is_exact() {
    let mut env = two_rooms(37);
    env.reset(&at(&env, 64, 45, 0.0)).expect("reset");
    let mut rec = Recorder::default();
    run_frontier(&mut env, &MacroConfig::default(), &mut rec, |_, _, _| {});
    assert_eq!(env.steps(), 37);
    let r = rec.finish(
        &agent::EpisodeInfo {
            method: "frontier",
            dataset: "fake",
            scene: "two-rooms",
            index: 0,
            seed: 0,
            start: at(&env, 64, 45, 0.0),
            explorable_m2: 0.0,
        },
        env.map(),
        None,
        37,
    );
    assert_eq!(r.steps_taken, 37);
    assert_eq!(r.ended, "budget");
    // Extra steps after the budget change nothing.
    let s = env.step(sim::Action::MoveForward);
    assert!(s.truncated && env.steps() == 37);
}

#[test]
fn navigation_reaches_a_goal_through_the_door() {
    let mut env = two_rooms(1000);
    env.reset(&at(&env, 64, 30, 0.0)).expect("reset");
    let goal = (64, 98); // in the other room, behind the inner wall
    let mut runner = MacroRunner::new(MacroConfig {
        max_steps: 400,
        stop_when_explored: false,
        ..MacroConfig::default()
    });
    let o = runner.run(&mut env, MacroAction::Navigate { goal }, |_, _| {});
    assert_eq!(o.status, MacroStatus::Done, "{o:?}");
    let (r, c) = env.map().geometry().cell_of(env.pose().x, env.pose().z);
    assert!(
        (r - 64).abs() <= 3 && (c - 98).abs() <= 3,
        "ended at ({r}, {c})"
    );
}

#[test]
fn arbitrary_goals_are_navigated_to_the_end_frontier_goals_stop_when_seen() {
    let goal = (64, 98); // behind the inner wall, far from any frontier at the start
    let base = MacroConfig {
        max_steps: 400,
        ..MacroConfig::default()
    };
    let run = |cfg: MacroConfig| {
        let mut env = two_rooms(1000);
        env.reset(&at(&env, 64, 30, 0.0)).expect("reset");
        MacroRunner::new(cfg).run(&mut env, MacroAction::Navigate { goal }, |_, _| {})
    };
    let arbitrary = run(agent::oc::Method::Arbitrary.macro_config(&base));
    assert_eq!(arbitrary.status, MacroStatus::Done, "{arbitrary:?}");
    // A frontier method's navigation to the same cell ends as soon as no
    // frontier is left near it, long before arriving.
    let full = run(agent::oc::Method::Full.macro_config(&base));
    assert_eq!(full.status, MacroStatus::Explored, "{full:?}");
    assert!(
        full.steps < arbitrary.steps / 4,
        "{full:?} vs {arbitrary:?}"
    );
}

#[test]
fn unreachable_goals_are_blacklisted() {
    let mut env = two_rooms(1000);
    env.reset(&at(&env, 64, 30, 0.0)).expect("reset");
    // Deep inside the solid border, known occupied once seen: mark it.
    let goal = (5, 5);
    for r in 0..12 {
        for c in 0..128 {
            env.map_mut().layer_mut(Layer::Occupancy).set(r, c);
        }
    }
    let mut runner = MacroRunner::new(MacroConfig::default());
    let o = runner.run(&mut env, MacroAction::Navigate { goal }, |_, _| {});
    assert_eq!((o.status, o.steps), (MacroStatus::Unreachable, 0));
    assert!(env.map().blacklist().get(5, 5));
}

#[test]
fn frontier_agent_explores_the_fake_house_completely() {
    let mut env = two_rooms(3000);
    let start = at(&env, 64, 30, 1.0);
    env.reset(&start).expect("reset");
    let mut rec = Recorder::default();
    run_frontier(&mut env, &MacroConfig::default(), &mut rec, |_, _, _| {});
    let r = rec.finish(
        &agent::fake::episode_info("frontier", "two-rooms", start, 0.0, 0),
        env.map(),
        None,
        3000,
    );
    let last = *r.coverage.last().expect("steps");
    assert!(last > 0.97, "coverage {last}");
    assert_eq!(
        r.ended, "explored",
        "stops when no reachable frontier is left ({} steps)",
        r.steps_taken
    );
    // Coverage never decreases and the record is self-consistent.
    assert!(r.coverage.windows(2).all(|w| w[1] >= w[0]));
    assert_eq!(r.coverage.len(), 3000);
    let decoded = r.final_map.decode();
    assert_eq!(decoded.len(), 128 * 128);
}

#[test]
fn frontier_agent_without_sweeps_turns_only_to_face_goals_and_still_finishes() {
    let run = |sweeps: bool| {
        let mut env = two_rooms(3000);
        let start = at(&env, 64, 30, 1.0);
        env.reset(&start).expect("reset");
        let mut rec = Recorder::default();
        let fcfg = FrontierConfig {
            sweeps,
            ..FrontierConfig::default()
        };
        run_frontier_with(
            &mut env,
            &MacroConfig::default(),
            &fcfg,
            &mut rec,
            |_, _, _| {},
        );
        rec.finish(
            &agent::fake::episode_info("frontier", "two-rooms", start, 0.0, 0),
            env.map(),
            None,
            3000,
        )
    };
    let full_turns = |r: &agent::EpisodeRecord| {
        r.macros
            .iter()
            .filter(|m| matches!(m.action, MacroAction::Rotate { angle_rad } if angle_rad >= TAU))
            .count()
    };
    let with = run(true);
    let without = run(false);
    assert!(full_turns(&with) > 0, "the default agent sweeps");
    assert_eq!(full_turns(&without), 0);
    // Any turn left is a partial one, towards a goal it arrived at.
    assert!(without.macros.iter().all(|m| match m.action {
        MacroAction::Rotate { angle_rad } => angle_rad.abs() <= std::f32::consts::PI + 1e-4,
        MacroAction::Navigate { .. } => true,
    }));
    let last = *without.coverage.last().expect("steps");
    assert!(last > 0.97, "coverage {last}");
    assert_eq!(without.ended, "explored", "{} steps", without.steps_taken);
    assert_ne!(with.trajectory, without.trajectory);
}

fn box_house() -> Arc<SceneAsset> {
    // Two rooms 5 x 4 m joined by a 1 m door, from a plan grid.
    let cell = 0.05f32;
    let (rows, cols) = (84usize, 204usize);
    let mut solid = vec![false; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let border = r < 2 || c < 2 || r >= rows - 2 || c >= cols - 2;
            let wall = (101..103).contains(&c) && !(32..52).contains(&r);
            solid[r * cols + c] = border || wall;
        }
    }
    let grid = OccupancyGrid {
        rows,
        cols,
        cell_m: cell,
        x0: 0.0,
        z0: 0.0,
        solid,
        label: None,
    };
    let scene =
        extrude(&grid, Path::new("two-rooms"), &FloorPlanOptions::default()).expect("extrude");
    Arc::new(SceneAsset::new(scene, &Footprint::default(), 0.05).expect("asset"))
}

/// The bundled agent's body and camera.
fn bundled_spec() -> AgentSpec {
    AgentSpec::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/agents/agent.urdf"),
    )
    .expect("urdf")
}

#[test]
fn frontier_agent_finishes_a_small_simulated_house() {
    let asset = box_house();
    let spec = bundled_spec();
    let mut env = ExploreEnv::new(cfg(1000), spec).expect("env");
    let start = AgentPose {
        x: 2.5,
        z: 2.0,
        yaw: 0.5,
    };
    let ep = Episode {
        scene: asset.clone(),
        start,
    };
    let info = agent::EpisodeInfo {
        method: "frontier",
        dataset: "test",
        scene: "two-rooms",
        index: 0,
        seed: 0,
        start,
        explorable_m2: asset.component.area_m2,
    };
    env.reset(&ep).expect("reset");
    let mut rec = Recorder::default();
    run_frontier(&mut env, &MacroConfig::default(), &mut rec, |_, _, _| {});
    let r = rec.finish(&info, env.map(), Some(env.explorable()), 1000);
    let last = *r.coverage.last().expect("steps");
    assert!(
        last > 0.95,
        "coverage {last} after {} steps ({})",
        r.steps_taken,
        r.ended
    );
    // Deterministic: the same episode again gives the same record.
    env.reset(&ep).expect("reset");
    let mut rec2 = Recorder::default();
    run_frontier(&mut env, &MacroConfig::default(), &mut rec2, |_, _, _| {});
    let r2 = rec2.finish(&info, env.map(), Some(env.explorable()), 1000);
    assert_eq!(r, r2);
    // The final map marks what was explorable and left unexplored: the
    // explorable cells that are neither explored nor another class.
    let cells = r.final_map.decode();
    let map = env.map();
    let cols = r.final_map.cols;
    let mut unseen = 0;
    for (i, &k) in cells.iter().enumerate() {
        let (row, col) = (i / cols, i % cols);
        let explored = map.layer(mapping::Layer::Explored).get(row, col);
        if k == agent::episode::class::UNSEEN {
            assert!(
                env.explorable().get(row, col) && !explored,
                "cell {row},{col}"
            );
            unseen += 1;
        }
        if k == agent::episode::class::UNEXPLORED {
            assert!(!env.explorable().get(row, col), "cell {row},{col}");
        }
    }
    let covered = r.coverage.last().copied().unwrap_or(0.0);
    assert_eq!(
        unseen > 0,
        covered < 1.0,
        "{unseen} unseen at coverage {covered}"
    );
}

/// Navigations to `points` (one each, until 400 steps) by `method` with
/// `snap`: how many there were, and how many ended before a single step
/// (wasted decisions).
fn wasted_navigations(
    method: agent::oc::Method,
    snap: agent::oc::Snap,
    points: &[[f32; 2]],
) -> (usize, usize) {
    use agent::oc::{OptionRunner, NAVIGATE};
    let mut env = two_rooms(400);
    env.reset(&at(&env, 64, 30, 0.0)).expect("reset");
    let mut runner = OptionRunner::new(method, &MacroConfig::default(), snap, 1.0);
    let (mut navs, mut failed) = (0, 0);
    for a in points {
        if env.done() {
            break;
        }
        let o = runner.run(&mut env, NAVIGATE, a, |_, _| {});
        if matches!(o.action, MacroAction::Navigate { .. }) {
            navs += 1;
            failed += usize::from(o.outcome.steps == 0);
        }
    }
    (navs, failed)
}

/// `n` points spread over the map, `[-1, 1]^2` (golden angle, radii
/// cycling).
fn spread_points(n: usize) -> Vec<[f32; 2]> {
    (0..n)
        .map(|i| {
            let t = i as f32 * 2.399_963;
            let r = ((i % 17) as f32 + 0.5) / 17.0;
            [r * t.cos(), r * t.sin()]
        })
        .collect()
}

#[test]
fn reachable_snapping_wastes_few_navigations_on_frontier_cells_it_cannot_drive_to() {
    use agent::oc::{Method, Snap};
    let points = spread_points(200);
    let run = |snap| wasted_navigations(Method::Full, snap, &points);
    let (navs_r, failed_r) = run(Snap::Reachable);
    let (navs_c, failed_c) = run(Snap::Cell);
    assert!(navs_r > 0 && navs_c > 0);
    assert!(
        failed_r * 10 <= navs_r,
        "reachable: {failed_r} of {navs_r} navigations took no step"
    );
    assert!(
        failed_r * 3 < failed_c,
        "reachable {failed_r}/{navs_r} vs cell {failed_c}/{navs_c}"
    );
}

#[test]
fn arbitrary_goals_outside_the_house_lead_to_the_nearest_reachable_cell_with_reachable_snapping() {
    use agent::oc::{Method, Snap};
    // Points over the whole map: the 128-cell house sits in its middle, so
    // most of them are outside it.
    let points = spread_points(400);
    let (navs_r, failed_r) = wasted_navigations(Method::Arbitrary, Snap::Reachable, &points);
    let (navs_c, failed_c) = wasted_navigations(Method::Arbitrary, Snap::Cell, &points);
    assert!(navs_r > 0 && navs_c > 0);
    // As sampled: once the outer walls are seen, goals outside are
    // unreachable and end without a step.
    assert!(
        failed_c * 3 > navs_c,
        "cell: {failed_c} of {navs_c} navigations took no step"
    );
    assert!(
        failed_r * 5 <= navs_r,
        "reachable: {failed_r} of {navs_r} navigations took no step"
    );
}

/// The paper's reward counts what becomes known anywhere, free or
/// obstacle: on the same episode it sums to more than the coverage reward
/// (walls are known but not explorable), and both sum to what they say.
#[test]
fn the_known_area_reward_counts_obstacles_too() {
    let run = |reward: agent::Reward| {
        let world = FakeWorld::room(128, 60, 90, true, 20);
        let mut env = FakeEnv::new(EnvConfig { reward, ..cfg(300) }, world).expect("fake env");
        env.range_cells = 30.0;
        env.reset(&at(&env, 64, 45, 0.0)).expect("reset");
        let mut rewards = Vec::new();
        let mut last = None;
        let mut rec = Recorder::default();
        run_frontier(&mut env, &MacroConfig::default(), &mut rec, |_, r, _| {
            rewards.push(r.reward);
            last = Some(r.obs.coverage);
        });
        (rewards, last.expect("steps"))
    };
    let (cov, c) = run(agent::Reward::Coverage);
    let (known, k) = run(agent::Reward::Known);
    assert_eq!(cov.len(), known.len(), "the same episode");
    let sum = |v: &[f64]| v.iter().sum::<f64>();
    // What the first view showed is not a step's reward.
    assert!(sum(&cov) > 0.1 && sum(&cov) <= c.ratio + 1e-9);
    assert!(
        sum(&known) > sum(&cov) + 0.01,
        "{} vs {}",
        sum(&known),
        sum(&cov)
    );
    assert!(known.iter().all(|&r| r >= 0.0));
    assert!(sum(&known) <= k.known_cells as f64 / k.explorable_cells as f64 + 1e-9);
}

/// The macro-actions a runner makes of navigation samples at `points`
/// (one each, until 400 steps), from the same start.
fn navigation_macros(mut runner: agent::oc::OptionRunner, points: &[[f32; 2]]) -> Vec<MacroAction> {
    use agent::oc::NAVIGATE;
    let mut env = two_rooms(400);
    env.reset(&at(&env, 64, 30, 0.0)).expect("reset");
    let mut out = Vec::new();
    for a in points {
        if env.done() {
            break;
        }
        out.push(runner.run(&mut env, NAVIGATE, a, |_, _| {}).action);
    }
    out
}

/// `goals = "anywhere"` gives `full` the navigation of `arbitrary`: the
/// same samples become the same macro-actions, goal for goal, and not the
/// frontier goals `full` takes by default.
#[test]
fn full_with_goals_anywhere_navigates_as_arbitrary_does() {
    use agent::oc::{Goals, Method, OptionRunner, Snap};
    let points = spread_points(60);
    let runner = |m: Method, g: Goals| {
        OptionRunner::new(m, &MacroConfig::default(), Snap::Reachable, 1.0).with_goals(g)
    };
    let arbitrary = navigation_macros(runner(Method::Arbitrary, Goals::Frontier), &points);
    let anywhere = navigation_macros(runner(Method::Full, Goals::Anywhere), &points);
    let frontier = navigation_macros(runner(Method::Full, Goals::Frontier), &points);
    assert!(arbitrary.len() > 5, "{arbitrary:?}");
    assert_eq!(anywhere, arbitrary);
    assert_ne!(frontier, arbitrary);
    assert!(
        !runner(Method::Full, Goals::Anywhere)
            .macro_config()
            .stop_when_explored
    );
}

/// With a stall snap, a policy with goals anywhere that keeps choosing
/// where nothing is left to see is sent to the frontier nearest its goal
/// after that many fruitless navigations, and maps more; without it, it
/// goes where it chose and maps nothing.
#[test]
fn a_stall_snap_sends_fruitless_goals_anywhere_to_the_frontier() {
    use agent::oc::{Goals, Method, OptionRunner, Snap, LOOK, NAVIGATE};
    let run = |after: u32| {
        let mut env = two_rooms(1000);
        env.reset(&at(&env, 64, 45, 0.0)).expect("reset");
        let mut runner =
            OptionRunner::new(Method::Full, &MacroConfig::default(), Snap::Reachable, 1.0)
                .with_goals(Goals::Anywhere)
                .with_stall_snap(after);
        // A full turn maps the first room; the door stays a frontier.
        runner.run(&mut env, LOOK, &[1.0], |_, _| {});
        (0..3)
            .map(|_| {
                // The map's centre, in the first room: mapped by the first
                // navigation there, then nothing is left to see.
                let o = runner.run(&mut env, NAVIGATE, &[0.0, 0.0], |_, _| {});
                let MacroAction::Navigate { goal } = o.action else {
                    panic!("a navigation: {:?}", o.action);
                };
                (goal, o.reward())
            })
            .collect::<Vec<_>>()
    };
    let kept = run(0);
    assert!(
        kept.iter().all(|&(g, _)| g == kept[0].0),
        "without the snap, the same goal: {kept:?}"
    );
    assert!(kept[1].1 == 0.0 && kept[2].1 == 0.0, "{kept:?}");
    let snapped = run(1);
    assert_eq!(
        snapped[..2],
        kept[..2],
        "the policy's goals until a fruitless one"
    );
    assert_ne!(snapped[2].0, kept[2].0, "then it goes elsewhere");
    assert!(snapped[2].1 > 0.0, "and maps more: {snapped:?}");
}

/// With RGB-D every step from one camera, one pass renders both images:
/// `rgb()` is the frame an RGB render at the camera's pose gives, and it
/// follows the agent from step to step.
#[test]
fn rgb_every_step_is_the_frame_of_an_rgb_render_at_the_pose() {
    let asset = box_house();
    let spec = bundled_spec();
    let cfg = EnvConfig {
        max_steps: 10,
        sensor: agent::SensorConfig::full_256(),
        ..Default::default()
    };
    let s = cfg.sensor;
    let mut env = ExploreEnv::new(cfg, spec).expect("env");
    let start = AgentPose {
        x: 2.5,
        z: 2.0,
        yaw: 0.5,
    };
    env.reset(&Episode {
        scene: asset.clone(),
        start,
    })
    .expect("reset");
    let camera = sim::Camera {
        width: s.rgb_width,
        height: s.rgb_height,
        hfov_rad: s.hfov_deg.to_radians(),
        max_depth_m: s.max_depth_m,
    };
    let mut seen = Vec::new();
    for action in [sim::Action::TurnLeft, sim::Action::MoveForward] {
        env.step(action);
        let pose = env.camera_pose().expect("a pose");
        let mut want = sim::Frame::default();
        let opts = sim::RenderOptions {
            rgb: true,
            parallel: false,
        };
        asset
            .caster
            .render(&asset.scene, &camera, &pose, opts, &mut want);
        let got = env.rgb();
        assert_eq!((got.width, got.height), (s.rgb_width, s.rgb_height));
        assert!(got.rgb == want.rgb, "the RGB of a render at the pose");
        assert!(got.rgb.iter().any(|&b| b != 0));
        seen.push(got.rgb.clone());
    }
    assert!(seen[0] != seen[1], "the image follows the agent");
}
