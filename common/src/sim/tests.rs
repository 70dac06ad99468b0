use super::*;
use crate::config::{ScenarioConfig, Span};

fn still_object(cx: f64, cy: f64, size: f64, entry_tick: u64) -> ObjectPlan {
    ObjectPlan {
        bbox: Aabb::centred(cx, cy, size, size),
        entry_tick,
        heading: 0.0,
        speed: 0.0,
        moving: false,
        class: 0,
    }
}

fn layout(sensors: Vec<Sensor>, objects: Vec<ObjectPlan>) -> EpisodeLayout {
    EpisodeLayout {
        sensors,
        objects,
        agent_steps: 10,
        ticks_per_step: 1,
        required_fraction: 1.0,
        dynamics: ObjectDynamics::FROZEN,
        zone_dynamics: Vec::new(),
        exit_region: Aabb::scene(),
        switches: Vec::new(),
    }
}

#[test]
fn sensor_is_clamped_at_the_border() {
    let mut sensor = Sensor { view: Aabb::centred(0.9, 0.0, 0.2, 0.2), speed: 0.5 };
    sensor.apply(Action::Right);
    assert_eq!(sensor.view.x1, 1.0);
    assert!((sensor.view.x0 - 0.8).abs() < 1e-12);
    sensor.apply(Action::Up);
    assert!((sensor.view.y1 - 0.6).abs() < 1e-12);
}

#[test]
fn capture_needs_the_whole_box_by_default() {
    let view = Aabb::centred(0.0, 0.0, 0.4, 0.4);
    assert!(captures(&view, &Aabb::centred(0.1, 0.1, 0.1, 0.1), 1.0));
    assert!(!captures(&view, &Aabb::centred(0.19, 0.0, 0.1, 0.1), 1.0));
    // Half the box inside is enough at 0.5.
    assert!(captures(&view, &Aabb::centred(0.2, 0.0, 0.1, 0.1), 0.5));
    assert!(!captures(&view, &Aabb::centred(0.23, 0.0, 0.1, 0.1), 0.5));
}

#[test]
fn first_capture_is_rewarded_once() {
    let sensors = vec![Sensor { view: Aabb::centred(-0.5, 0.0, 0.4, 0.4), speed: 0.5 }];
    let objects = vec![still_object(0.0, 0.0, 0.1, 0), still_object(-0.5, 0.0, 0.1, 0)];
    let mut episode = Episode::from_layout(layout(sensors, objects), 7);
    assert_eq!(episode.captured(), 0);
    // Staying captures the object under the view; moving right then captures the other.
    assert_eq!(episode.step(&[Action::Stay]), 1);
    assert_eq!(episode.step(&[Action::Right]), 1);
    assert_eq!(episode.step(&[Action::Left]), 0);
    assert_eq!((episode.captured(), episode.appeared()), (2, 2));
}

#[test]
fn objects_enter_at_their_tick_and_leave_across_the_border() {
    let mut leaving = still_object(0.95, 0.0, 0.05, 0);
    leaving.moving = true;
    leaving.speed = 0.1;
    let objects = vec![leaving, still_object(0.0, 0.0, 0.05, 3)];
    let mut episode = Episode::from_layout(layout(vec![], objects), 1);
    assert_eq!(episode.present_ids(), &[0]);
    episode.step(&[]);
    assert!(episode.present_ids().is_empty());
    assert_eq!(episode.objects()[0].phase, ObjectPhase::Left);
    episode.step(&[]);
    episode.step(&[]);
    assert!(episode.present_ids().is_empty());
    episode.step(&[]);
    assert_eq!(episode.present_ids(), &[1]);
    assert_eq!(episode.appeared(), 2);
}

#[test]
fn episode_ends_at_its_drawn_step() {
    let config = ScenarioConfig::default();
    let mut episode = Episode::new(&config, 3);
    let limit = episode.agent_step_limit();
    assert!(config.episode.agent_steps.min <= limit && limit <= config.episode.agent_steps.max);
    let actions = vec![Action::Stay; episode.sensors().len()];
    for _ in 0..limit {
        assert!(!episode.is_done());
        episode.step(&actions);
    }
    assert!(episode.is_done());
    assert_eq!(episode.tick(), u64::from(limit) * u64::from(episode.ticks_per_step()));
}

/// FNV-1a over 64-bit words: a digest whose value is fixed by its inputs alone (std's hasher is not).
fn fnv(digest: &mut u64, word: u64) {
    for byte in word.to_le_bytes() {
        *digest ^= u64::from(byte);
        *digest = digest.wrapping_mul(0x0100_0000_01b3);
    }
}

/// One default-scenario episode under a fixed random action sequence: every sensor view, every object's box,
/// phase and capture, tick by tick, folded into one digest; with the episode's ticks, captures and arrivals.
fn default_trace(seed: u64) -> String {
    use rand::RngExt;
    use rand::SeedableRng;
    let mut episode = Episode::new(&ScenarioConfig::default(), seed);
    let mut actions_rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ 0x5eed);
    let mut digest = 0xcbf2_9ce4_8422_2325_u64;
    let mut actions = vec![Action::Stay; episode.sensors().len()];
    while !episode.is_done() {
        for action in &mut actions {
            *action = Action::ALL[actions_rng.random_range(0..Action::COUNT)];
        }
        episode.step_observed(&actions, |scene, report| {
            fnv(&mut digest, report.tick);
            fnv(&mut digest, u64::from(report.reward));
            for sensor in scene.sensors() {
                sensor.view.corners().iter().for_each(|c| fnv(&mut digest, c.to_bits()));
            }
            for object in scene.objects() {
                object.bbox.corners().iter().for_each(|c| fnv(&mut digest, c.to_bits()));
                fnv(&mut digest, object.phase as u64 * 2 + u64::from(object.captured));
            }
        });
    }
    format!("{seed} {digest:016x} {} {} {}", episode.tick(), episode.captured(), episode.appeared())
}

/// The paper's scenario is what every published figure of the project was measured on: its episodes must stay
/// the same, bit for bit, whatever traffic options the simulator gains. The trace was recorded before the first
/// of them (`VSN_RECORD_TRACE=1` rewrites it, which is a change to review, never a fix).
#[test]
fn default_scenario_episodes_are_unchanged_bit_for_bit() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/sim/default_trace.txt");
    let traces: Vec<String> = (0..64).map(default_trace).collect();
    if std::env::var_os("VSN_RECORD_TRACE").is_some() {
        std::fs::write(&path, traces.join("\n") + "\n").unwrap();
    }
    let recorded = std::fs::read_to_string(&path).unwrap();
    let recorded: Vec<&str> = recorded.lines().collect();
    assert_eq!(recorded.len(), traces.len(), "{} holds {} episodes", path.display(), recorded.len());
    for (now, then) in traces.iter().zip(recorded) {
        assert_eq!(now, then, "episode (seed digest ticks captured appeared) differs from the recorded trace");
    }
}

/// A scenario of one zone and nothing else moving it: the statistics tests' base.
fn zoned(zone: &str, traffic: &str) -> ScenarioConfig {
    let text = format!(
        "[episode]\nagent_steps = [400, 400]\nticks_per_step = [1, 1]\n[traffic]\n{traffic}\n[[traffic.zones]]\n{zone}\n"
    );
    ScenarioConfig::from_toml_str(&text).unwrap()
}

fn binomial_band(expected: f64, trials: f64, p: f64) -> f64 {
    // Five standard deviations: a test that fails by chance once in millions of runs.
    5.0 * (trials * p * (1.0 - p)).sqrt().max(1.0) + 1e-9 * expected
}

#[test]
fn each_zone_sends_platoons_at_its_rate_with_their_sizes_and_gaps() {
    let mut config = zoned(
        "region = [-1.0, -0.5, -0.9, 0.5]\nrate = 0.02\nplatoon = [2, 4]\nplatoon_gap = 3\nheading = [-0.2, 0.2]",
        "",
    );
    config.traffic.zones.push(config.traffic.zones[0].clone());
    let east = &mut config.traffic.zones[1];
    east.region = [0.9, -0.5, 1.0, 0.5];
    east.heading = Span::new(3.0, 3.2);
    east.rate = 0.05;
    east.platoon = Span::fixed(1);
    let (mut platoons, mut arrivals) = ([0usize; 2], [0usize; 2]);
    let episodes = 200;
    for seed in 0..episodes {
        let layout = draw_layout(&config, &mut <rand_pcg::Pcg64Mcg as rand::SeedableRng>::seed_from_u64(seed));
        for zone in 0..2 {
            let config = &config.traffic.zones[zone];
            // Zones draw in turn, a platoon's members one after the other: in the layout's order a platoon is a
            // run of entries `platoon_gap` apart, at most `platoon.max` long.
            let ticks: Vec<u64> =
                layout.objects.iter().filter(|o| usize::from(o.class) == zone + 1).map(|o| o.entry_tick).collect();
            arrivals[zone] += ticks.len();
            let mut run = 0;
            for (index, &tick) in ticks.iter().enumerate() {
                let follows = index > 0 && tick == ticks[index - 1] + u64::from(config.platoon_gap);
                if follows && run < config.platoon.max {
                    run += 1;
                } else {
                    platoons[zone] += 1;
                    run = 1;
                }
            }
            for object in layout.objects.iter().filter(|o| usize::from(o.class) == zone + 1) {
                let [x0, y0, x1, y1] = config.region;
                let (cx, cy) = object.bbox.centre();
                assert!(cx >= x0 && cx <= x1 && cy >= y0 && cy <= y1, "arrival outside its zone: {cx}, {cy}");
                assert!(object.moving && (config.heading.min..=config.heading.max).contains(&object.heading));
            }
        }
    }
    let trials = (episodes * 399) as f64;
    for (zone, rate, mean_size) in [(0, 0.02, 3.0), (1, 0.05, 1.0)] {
        let expected = rate * trials;
        let band = binomial_band(expected, trials, rate);
        let measured = platoons[zone] as f64;
        assert!((measured - expected).abs() <= band, "zone {zone}: {measured} platoons, expected {expected} ± {band}");
        let size = arrivals[zone] as f64 / measured;
        assert!((size - mean_size).abs() < 0.1, "zone {zone}: {size} objects a platoon, expected {mean_size}");
    }
}

#[test]
fn a_light_holds_its_zone_in_red_and_releases_the_platoons_at_green() {
    let config =
        zoned("region = [-1.0, 0.0, -0.9, 0.0]\nrate = 0.1\nlight = { period = 50, green = 10, phase = 7 }", "");
    let light = config.traffic.zones[0].light.unwrap();
    let (mut arrivals, mut kept) = (0usize, 0.0);
    for seed in 0..100 {
        let layout = draw_layout(&config, &mut <rand_pcg::Pcg64Mcg as rand::SeedableRng>::seed_from_u64(seed));
        let total = u64::from(layout.agent_steps);
        for object in &layout.objects {
            assert!(light.is_green(object.entry_tick), "an arrival at tick {} in red", object.entry_tick);
        }
        arrivals += layout.objects.len();
        // A platoon that sets off at tick t in red waits to the next green; one whose green comes after the end
        // never enters. Expected arrivals: the rate over the ticks whose next green is inside the episode.
        kept += (1..total).filter(|&t| light.next_green(t) < total).count() as f64;
    }
    // Several platoons held through one red set off on the same green tick: more arrivals a green tick than the
    // rate alone gives.
    let band = binomial_band(0.1 * kept, kept, 0.1);
    assert!((arrivals as f64 - 0.1 * kept).abs() <= band, "{arrivals} arrivals, expected {} ± {band}", 0.1 * kept);
}

#[test]
fn smooth_motion_changes_heading_and_speed_by_their_noise_and_exits_at_their_rate() {
    let mut config = zoned(
        "region = [-0.1, -0.1, 0.1, 0.1]\nrate = 0.05\nspeed = [0.0005, 0.02]\nstop_probability = 0.0",
        "heading_noise = 0.05\nspeed_noise = 0.1\nexit_probability = 0.01\nexit_region = [-1.0, -0.75, 1.0, 0.75]",
    );
    // The paper's turns and reversals off, so headings change by the noise alone.
    config.objects.max_turn_rate = 0.0;
    config.objects.turn_rate_jitter = 0.0;
    config.objects.reverse_probability = 0.0;
    let (mut heading_steps, mut log_speed_steps) = (Vec::new(), Vec::new());
    let (mut trials, mut exits) = (0u64, 0u64);
    for seed in 0..40 {
        let mut episode = Episode::new(&config, seed);
        let mut before: Vec<(f64, f64, ObjectPhase)> =
            episode.objects().iter().map(|o| (o.heading, o.speed, o.phase)).collect();
        let actions = vec![Action::Stay; episode.sensors().len()];
        while !episode.is_done() {
            episode.step(&actions);
            for (object, then) in episode.objects().iter().zip(&mut before) {
                let (cx, cy) = object.bbox.centre();
                let inside = cx.abs() <= 1.0 && cy.abs() <= 0.75;
                // An exit draw is made for every object present after its move and still inside the region.
                if then.2 != ObjectPhase::Left && object.phase != ObjectPhase::Pending && inside {
                    trials += 1;
                    exits += u64::from(object.phase == ObjectPhase::Left);
                }
                if then.2 == ObjectPhase::Present && object.phase == ObjectPhase::Present {
                    heading_steps.push(object.heading - then.0);
                    // Speeds near the range's ends are clamped: only those far inside count.
                    if then.1 > 0.004 && then.1 < 0.01 {
                        log_speed_steps.push((object.speed / then.1).ln());
                    }
                }
                if object.phase == ObjectPhase::Present {
                    assert!(object.speed >= 0.001 - 1e-12 && object.speed <= 0.04 + 1e-12, "{}", object.speed);
                    assert!(cy_within(object, 0.75), "an object beyond the exit region: {:?}", object.bbox);
                }
                *then = (object.heading, object.speed, object.phase);
            }
        }
    }
    let sd = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let (heading_sd, log_speed_sd) = (sd(&heading_steps), sd(&log_speed_steps));
    assert!((heading_sd - 0.05).abs() < 0.002, "heading steps sd {heading_sd} of {}", heading_steps.len());
    assert!((log_speed_sd - 0.1).abs() < 0.004, "log speed steps sd {log_speed_sd} of {}", log_speed_steps.len());
    let rate = exits as f64 / trials as f64;
    let band = binomial_band(0.01 * trials as f64, trials as f64, 0.01) / trials as f64;
    assert!((rate - 0.01).abs() <= band, "inside exits {rate} a tick over {trials}, expected 0.01 ± {band}");
}

fn cy_within(object: &SceneObject, half_height: f64) -> bool {
    object.bbox.centre().1.abs() <= half_height
}

#[test]
fn zoned_initial_objects_lie_in_the_exit_region_and_are_counted_by_traffic_initial() {
    let config =
        zoned("region = [-1.0, -0.5, -0.9, 0.5]\nrate = 0.0", "initial = [3, 6]\nexit_region = [-1.0, -0.5, 1.0, 0.5]");
    for seed in 0..50 {
        let layout = draw_layout(&config, &mut <rand_pcg::Pcg64Mcg as rand::SeedableRng>::seed_from_u64(seed));
        assert!((3..=6).contains(&layout.objects.len()), "{}", layout.objects.len());
        for object in &layout.objects {
            let b = object.bbox;
            assert!(object.entry_tick == 0, "{object:?}");
            assert!(
                b.x0 >= -1.0 && b.x1 <= 1.0 && b.y0 >= -0.5 - 1e-12 && b.y1 <= 0.5 + 1e-12,
                "{b:?} not in the region"
            );
        }
    }
}

#[test]
fn a_capture_two_views_share_counts_for_neither_in_the_difference_rewards() {
    let view = |cx: f64| Sensor { view: Aabb::centred(cx, 0.0, 0.4, 0.4), speed: 0.1 };
    // Object 0 under views 0 and 1, object 1 under view 2 alone.
    let sensors = vec![view(-0.5), view(-0.45), view(0.5)];
    let objects = vec![still_object(-0.47, 0.0, 0.1, 0), still_object(0.5, 0.0, 0.1, 0)];
    let mut episode = Episode::from_layout(layout(sensors, objects), 3);
    assert_eq!(episode.step(&[Action::Stay; 3]), 2);
    assert_eq!(episode.sensor_rewards(), &[1, 0, 1]);
    assert_eq!(episode.difference_rewards(), &[0, 0, 1]);
    // The next step captures nothing new: every difference is back to 0.
    assert_eq!(episode.step(&[Action::Stay; 3]), 0);
    assert_eq!(episode.difference_rewards(), &[0, 0, 0]);
}

#[test]
fn an_object_two_views_hold_at_different_ticks_of_a_step_counts_for_neither() {
    // An object walking right through view 0 (tick 1) and then view 1 (tick 5) in one 5-tick step.
    let sensors = vec![
        Sensor { view: Aabb::centred(-0.3, 0.0, 0.3, 0.3), speed: 0.1 },
        Sensor { view: Aabb::centred(0.3, 0.0, 0.3, 0.3), speed: 0.1 },
    ];
    let mut walker = still_object(-0.4, 0.0, 0.1, 0);
    (walker.moving, walker.speed) = (true, 0.15);
    let mut scene = layout(sensors, vec![walker]);
    scene.ticks_per_step = 5;
    let mut episode = Episode::from_layout(scene.clone(), 1);
    assert_eq!(episode.step(&[Action::Stay; 2]), 1);
    assert_eq!(episode.sensor_rewards(), &[1, 0]);
    assert_eq!(episode.difference_rewards(), &[0, 0], "view 1 would have caught it later in the step");
    // Without view 1 in its path, view 0's capture is its own.
    scene.sensors[1].view = Aabb::centred(0.3, 0.8, 0.3, 0.3);
    let mut episode = Episode::from_layout(scene, 1);
    assert_eq!(episode.step(&[Action::Stay; 2]), 1);
    assert_eq!(episode.difference_rewards(), &[1, 0]);
}

/// Each sensor's difference reward is the step's team reward less what the same step earns with that sensor
/// blinded, on every step of episodes of the paper's scene, the randomised one and the fitted site (exits,
/// zones, noise), under random actions.
#[test]
fn difference_rewards_are_the_team_reward_less_the_reward_without_the_sensor() {
    use rand::RngExt;
    use rand::SeedableRng;
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let scenarios = [
        ScenarioConfig::default(),
        ScenarioConfig::from_file(&configs.join("randomised.toml")).expect("randomised.toml"),
        ScenarioConfig::from_file(&configs.join("tud-campus.toml")).expect("tud-campus.toml"),
    ];
    let (mut steps, mut shared, mut own) = (0, 0, 0);
    for (c, config) in scenarios.iter().enumerate() {
        for seed in 0..100 {
            let mut episode = Episode::new(config, seed);
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed ^ (c as u64) << 32);
            // Odd seeds follow the greedy rule, which captures far more than random moves do.
            let mut greedy = crate::policy::Greedy::default();
            crate::policy::Policy::begin_episode(&mut greedy, &episode, seed);
            let mut actions = vec![Action::Stay; episode.sensors().len()];
            while !episode.is_done() {
                if seed % 2 == 1 {
                    crate::policy::Policy::act(&mut greedy, &episode, &mut actions);
                } else {
                    for action in &mut actions {
                        *action = Action::ALL[rng.random_range(0..Action::COUNT)];
                    }
                }
                let before = episode.clone();
                let team = episode.step(&actions);
                let differences = episode.difference_rewards().to_vec();
                for (sensor, &difference) in differences.iter().enumerate() {
                    let mut without = before.clone();
                    without.sensors_mut()[sensor] = Sensor { view: Aabb::centred(0.0, 0.0, 0.0, 0.0), speed: 0.0 };
                    let team_without = without.step(&actions);
                    assert_eq!(
                        difference,
                        team - team_without,
                        "config {c} seed {seed} step {} sensor {sensor}",
                        before.agent_step()
                    );
                }
                let credited: u32 = differences.iter().sum();
                assert!(credited <= team);
                (steps, shared, own) = (steps + 1, shared + team - credited, own + credited);
            }
        }
    }
    // Both kinds of capture happen often enough for the comparison to mean something.
    assert!(steps > 30_000 && shared > 100 && own > 3_000, "{steps} steps, {shared} shared, {own} own");
}

#[test]
fn id_switches_hand_an_object_over_to_an_uncaptured_successor_with_its_box_and_motion_at_their_rate() {
    let mut config = ScenarioConfig::default();
    // Every object present from the start, so that every later entry is a successor.
    config.objects.initial_fraction = Span::new(1.0, 1.0);
    config.episode.ticks_per_step = Span::fixed(1);
    config.episode.agent_steps = Span::fixed(100);
    let p = 0.02;
    config.traffic.id_switch_probability = p;
    config.validate().unwrap();
    let (mut trials, mut switches, mut recaptures) = (0u64, 0u64, 0u64);
    for seed in 0..100 {
        let mut episode = Episode::new(&config, seed);
        let actions = vec![Action::Stay; episode.sensors().len()];
        while !episode.is_done() {
            let before: Vec<SceneObject> = episode.objects().to_vec();
            // No switch can be due in the episode's last tick: its successor would never be seen.
            let last_tick = episode.agent_step() + 1 == episode.agent_step_limit();
            episode.step(&actions);
            let now = episode.objects();
            let was = |i: usize, phase| before[i].phase == phase;
            let entered: Vec<usize> = (0..now.len())
                .filter(|&i| was(i, ObjectPhase::Pending) && now[i].phase != ObjectPhase::Pending)
                .collect();
            let left: Vec<usize> =
                (0..now.len()).filter(|&i| was(i, ObjectPhase::Present) && now[i].phase == ObjectPhase::Left).collect();
            let mut handed_over = 0;
            for &i in &entered {
                let successor = &now[i];
                let predecessor = left
                    .iter()
                    .map(|&j| &now[j])
                    .find(|o| o.bbox == successor.bbox && o.heading == successor.heading && o.speed == successor.speed);
                let predecessor =
                    predecessor.unwrap_or_else(|| panic!("seed {seed}: object {i} entered with no predecessor"));
                assert!(successor.id > predecessor.id);
                assert_eq!((successor.moving, successor.class), (predecessor.moving, predecessor.class));
                // A new track starts uncaptured: captured now only where a view holds it in this tick.
                if successor.captured {
                    assert!(episode.sensors().iter().any(|s| captures(&s.view, &successor.bbox, 1.0)));
                    recaptures += u64::from(predecessor.captured);
                }
                handed_over += 1;
            }
            assert!(!last_tick || handed_over == 0, "seed {seed}: a switch in the last tick");
            if !last_tick {
                // A draw for every object present before the tick that did not walk out of the scene in it.
                let stayed =
                    (0..now.len()).filter(|&i| was(i, ObjectPhase::Present) && now[i].phase == ObjectPhase::Present);
                trials += stayed.count() as u64 + handed_over;
                switches += handed_over;
            }
        }
        let seen = episode.objects().iter().filter(|o| o.phase != ObjectPhase::Pending).count();
        assert_eq!(episode.appeared() as usize, seen, "seed {seed}: successors that never entered counted");
    }
    let band = binomial_band(p * trials as f64, trials as f64, p);
    assert!(
        (switches as f64 - p * trials as f64).abs() <= band,
        "{switches} switches in {trials} object-ticks, expected {} ± {band}",
        p * trials as f64
    );
    assert!(recaptures > 0, "no captured object's successor was captured again");
}
