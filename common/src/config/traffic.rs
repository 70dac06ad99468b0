//! Traffic as real sites have it, as scenario options: smooth motion (heading and speed that change a little each
//! tick), exits inside the scene, the region objects leave by, and entry zones with their own arrival rates,
//! platoons, a light's cycle and motion rules. Left out, every option is off and the scene is the paper's, bit for
//! bit: no option draws a random number unless it is set.
//!
//! Positions (regions) are scene coordinates, −1 to 1 on each axis with y up; speeds are scene-side fractions per
//! tick as in `[objects]`; headings are radians, 0 towards +x and π/2 towards +y.

use std::f64::consts::TAU;

use serde::{Deserialize, Serialize};

use super::ConfigError;
use super::scenario::{Span, count_span, fraction_span, non_negative, ordered, probability};

/// Objects one episode may hold in all: zoned arrivals stop there (a safeguard against a rate that would make
/// the relation encoding, quadratic in the objects present, run for hours).
pub const MAX_EPISODE_OBJECTS: usize = 1_000;

/// Objects one platoon may hold.
pub const MAX_PLATOON: u32 = 50;

/// The traffic options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrafficConfig {
    /// Standard deviation of a moving object's heading change per tick, radians (a Gaussian walk on top of the
    /// turn rate); 0 leaves headings to the turn rate alone.
    pub heading_noise: f64,
    /// Standard deviation of the log of a moving object's speed change per tick; the speed stays within
    /// `objects.speed` (or its zone's). 0 keeps each object's speed fixed.
    pub speed_noise: f64,
    /// Chance per tick that a present object leaves where it is (a door, a car park, a tracker that loses it).
    pub exit_probability: f64,
    /// Chance per tick that a present object's track switches to a new id, as a tracker's does: the object leaves
    /// and a new, uncaptured one takes its place with the same box and motion (so capturing it again earns
    /// again). Drawn when the episode is laid out (the switches do not depend on the views); 0 for none, and then
    /// not written (so that the settings a learner sends stay readable by actors of earlier builds).
    #[serde(skip_serializing_if = "is_zero")]
    pub id_switch_probability: f64,
    /// `[x0, y0, x1, y1]`: objects whose centre leaves this box are gone; by default the scene.
    pub exit_region: Option<[f64; 4]>,
    /// Objects present at the start, drawn per episode, when entry zones are given (they then replace
    /// `objects.count` and `objects.initial_fraction`); each belongs to a zone drawn by the zones' rates and lies
    /// anywhere in the exit region.
    pub initial: Span<u32>,
    /// Entry zones. When any is given, arrivals come from them alone instead of uniformly over the borders.
    pub zones: Vec<ZoneConfig>,
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            heading_noise: 0.0,
            speed_noise: 0.0,
            exit_probability: 0.0,
            id_switch_probability: 0.0,
            exit_region: None,
            initial: Span::fixed(0),
            zones: Vec::new(),
        }
    }
}

fn is_zero(value: &f64) -> bool {
    *value == 0.0
}

/// Where and how objects enter: a part of a border or a point inside, its arrival rate, its platoons and light,
/// and the motion rules of the objects it lets in (each left out is `[objects]`'s or `[traffic]`'s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZoneConfig {
    /// A name for tables and messages.
    #[serde(default)]
    pub name: String,
    /// `[x0, y0, x1, y1]`: arrivals' centres are drawn uniformly in this box (a point when x0 = x1 and y0 = y1).
    pub region: [f64; 4],
    /// Chance per tick that a platoon sets off (at most one a tick).
    pub rate: f64,
    /// Objects a platoon, drawn uniformly.
    #[serde(default = "single")]
    pub platoon: Span<u32>,
    /// Ticks between a platoon's members.
    #[serde(default = "one")]
    pub platoon_gap: u32,
    /// Heading of arrivals, radians, drawn uniformly.
    #[serde(default = "any_heading")]
    pub heading: Span<f64>,
    /// Speed of arrivals; `objects.speed` when left out.
    #[serde(default)]
    pub speed: Option<Span<f64>>,
    /// Chance per tick that a moving object stops.
    #[serde(default)]
    pub stop_probability: Option<f64>,
    /// Chance per tick that a stopped object starts.
    #[serde(default)]
    pub start_probability: Option<f64>,
    /// Chance per tick that a moving object reverses.
    #[serde(default)]
    pub reverse_probability: Option<f64>,
    /// Heading change per tick (see `traffic.heading_noise`).
    #[serde(default)]
    pub heading_noise: Option<f64>,
    /// Speed change per tick (see `traffic.speed_noise`).
    #[serde(default)]
    pub speed_noise: Option<f64>,
    /// Chance per tick of leaving inside the scene (see `traffic.exit_probability`).
    #[serde(default)]
    pub exit_probability: Option<f64>,
    /// A light on the zone: a platoon that would set off in red waits and sets off when it turns green.
    #[serde(default)]
    pub light: Option<LightConfig>,
}

impl ZoneConfig {
    /// A zone of one object a platoon, any heading, and every motion rule the scenario's own.
    pub fn new(name: impl Into<String>, region: [f64; 4], rate: f64) -> Self {
        Self {
            name: name.into(),
            region,
            rate,
            platoon: single(),
            platoon_gap: one(),
            heading: any_heading(),
            speed: None,
            stop_probability: None,
            start_probability: None,
            reverse_probability: None,
            heading_noise: None,
            speed_noise: None,
            exit_probability: None,
            light: None,
        }
    }
}

fn single() -> Span<u32> {
    Span::fixed(1)
}

fn one() -> u32 {
    1
}

fn any_heading() -> Span<f64> {
    Span::new(0.0, TAU)
}

/// A traffic light's cycle, in ticks: green at tick `t` when `(t + phase) mod period < green`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LightConfig {
    /// Ticks a cycle.
    pub period: u32,
    /// Green ticks at the start of each cycle.
    pub green: u32,
    /// Ticks into the cycle at tick 0.
    #[serde(default)]
    pub phase: u32,
}

impl LightConfig {
    /// Whether the light is green at `tick`.
    pub fn is_green(&self, tick: u64) -> bool {
        (tick + u64::from(self.phase)) % u64::from(self.period) < u64::from(self.green)
    }

    /// The first green tick from `tick` on.
    pub fn next_green(&self, tick: u64) -> u64 {
        let into = (tick + u64::from(self.phase)) % u64::from(self.period);
        if into < u64::from(self.green) { tick } else { tick + u64::from(self.period) - into }
    }
}

impl TrafficConfig {
    /// Whether any option is set: the paper's scene when not.
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// The exit region, the scene when none is given.
    pub fn exit_box(&self) -> [f64; 4] {
        self.exit_region.unwrap_or([-1.0, -1.0, 1.0, 1.0])
    }

    /// Checks every option; the error names the first field at fault.
    pub fn validate(&self) -> Result<(), ConfigError> {
        non_negative("traffic.heading_noise", self.heading_noise)?;
        non_negative("traffic.speed_noise", self.speed_noise)?;
        probability("traffic.exit_probability", self.exit_probability)?;
        probability("traffic.id_switch_probability", self.id_switch_probability)?;
        if let Some(region) = self.exit_region {
            region_within("traffic.exit_region", region, [-1.0, -1.0, 1.0, 1.0], "within the scene, [-1, -1, 1, 1]")?;
            if !(region[0] < region[2] && region[1] < region[3]) {
                return Err(out_of_range("traffic.exit_region", region, "a box of some area: x0 < x1 and y0 < y1"));
            }
        }
        ordered("traffic.initial", self.initial)?;
        if self.initial.max as usize > MAX_EPISODE_OBJECTS {
            return Err(ConfigError::OutOfRange {
                field: "traffic.initial".into(),
                value: self.initial.max.to_string(),
                expected: "at most 1000 objects",
            });
        }
        if self.zones.is_empty() && self.initial != Span::fixed(0) {
            return Err(ConfigError::OutOfRange {
                field: "traffic.initial".into(),
                value: format!("[{}, {}]", self.initial.min, self.initial.max),
                expected: "left out without traffic.zones (objects.count and objects.initial_fraction apply)",
            });
        }
        let exit = self.exit_box();
        for (index, zone) in self.zones.iter().enumerate() {
            zone.validate(&format!("traffic.zones[{index}]"), exit)?;
        }
        Ok(())
    }
}

impl ZoneConfig {
    fn validate(&self, at: &str, exit: [f64; 4]) -> Result<(), ConfigError> {
        let field = |name: &str| format!("{at}.{name}");
        region_within(
            &field("region"),
            self.region,
            exit,
            "within traffic.exit_region (or the scene), x0 ≤ x1, y0 ≤ y1",
        )?;
        if !(self.region[0] <= self.region[2] && self.region[1] <= self.region[3]) {
            return Err(out_of_range(&field("region"), self.region, "x0 ≤ x1 and y0 ≤ y1"));
        }
        probability(&field("rate"), self.rate)?;
        count_span(&field("platoon"), self.platoon)?;
        if self.platoon.max > MAX_PLATOON {
            return Err(ConfigError::OutOfRange {
                field: field("platoon"),
                value: self.platoon.max.to_string(),
                expected: "at most 50 objects a platoon",
            });
        }
        if self.platoon_gap < 1 {
            return Err(ConfigError::OutOfRange {
                field: field("platoon_gap"),
                value: self.platoon_gap.to_string(),
                expected: "at least 1 tick",
            });
        }
        for value in [self.heading.min, self.heading.max] {
            if !value.is_finite() {
                return Err(ConfigError::OutOfRange {
                    field: field("heading"),
                    value: value.to_string(),
                    expected: "finite radians",
                });
            }
        }
        ordered(&field("heading"), self.heading)?;
        if let Some(speed) = self.speed {
            fraction_span(&field("speed"), speed)?;
        }
        for (name, value) in [
            ("stop_probability", self.stop_probability),
            ("start_probability", self.start_probability),
            ("reverse_probability", self.reverse_probability),
            ("exit_probability", self.exit_probability),
        ] {
            if let Some(value) = value {
                probability(&field(name), value)?;
            }
        }
        for (name, value) in [("heading_noise", self.heading_noise), ("speed_noise", self.speed_noise)] {
            if let Some(value) = value {
                non_negative(&field(name), value)?;
            }
        }
        if let Some(light) = self.light {
            if light.period < 1 {
                return Err(ConfigError::OutOfRange {
                    field: field("light.period"),
                    value: light.period.to_string(),
                    expected: "at least 1 tick",
                });
            }
            if !(1..=light.period).contains(&light.green) {
                return Err(ConfigError::OutOfRange {
                    field: field("light.green"),
                    value: light.green.to_string(),
                    expected: "from 1 tick to the light's period",
                });
            }
            if light.phase >= light.period {
                return Err(ConfigError::OutOfRange {
                    field: field("light.phase"),
                    value: light.phase.to_string(),
                    expected: "below the light's period",
                });
            }
        }
        Ok(())
    }
}

fn out_of_range(field: &str, region: [f64; 4], expected: &'static str) -> ConfigError {
    ConfigError::OutOfRange { field: field.into(), value: format!("{region:?}"), expected }
}

/// Every coordinate finite and inside `outer`.
fn region_within(field: &str, region: [f64; 4], outer: [f64; 4], expected: &'static str) -> Result<(), ConfigError> {
    let [x0, y0, x1, y1] = region;
    let inside = |x: f64, y: f64| x >= outer[0] && x <= outer[2] && y >= outer[1] && y <= outer[3];
    if region.iter().all(|v| v.is_finite()) && inside(x0, y0) && inside(x1, y1) {
        Ok(())
    } else {
        Err(out_of_range(field, region, expected))
    }
}

#[cfg(test)]
mod tests {
    use super::super::ScenarioConfig;
    use super::*;

    const ZONED: &str = r#"
[traffic]
heading_noise = 0.02
speed_noise = 0.05
exit_probability = 0.001
exit_region = [-1.0, -0.75, 1.0, 0.75]
initial = [2, 4]

[[traffic.zones]]
name = "west"
region = [-1.0, -0.5, -0.95, 0.5]
rate = 0.05
platoon = [1, 3]
platoon_gap = 4
heading = [-0.3, 0.3]
speed = [0.002, 0.004]
stop_probability = 0.01
light = { period = 60, green = 20, phase = 5 }

[[traffic.zones]]
name = "door"
region = [0.2, 0.1, 0.2, 0.1]
rate = 0.01
"#;

    #[test]
    fn a_zoned_config_parses_and_round_trips_through_toml() {
        let config = ScenarioConfig::from_toml_str(ZONED).unwrap();
        assert_eq!(config.traffic.zones.len(), 2);
        assert_eq!(config.traffic.zones[0].light, Some(LightConfig { period: 60, green: 20, phase: 5 }));
        assert_eq!(config.traffic.zones[1].platoon, Span::fixed(1));
        assert_eq!(config.traffic.zones[1].heading, Span::new(0.0, TAU));
        let again = ScenarioConfig::from_toml_str(&config.to_toml_string()).unwrap();
        assert_eq!(again, config);
        assert!(ScenarioConfig::default().traffic.is_default());
        assert!(!config.traffic.is_default());
    }

    #[test]
    fn a_light_is_green_for_its_green_ticks_and_holds_the_rest_to_the_next_green() {
        let light = LightConfig { period: 10, green: 3, phase: 2 };
        let greens: Vec<u64> = (0..20).filter(|&t| light.is_green(t)).collect();
        assert_eq!(greens, [0, 8, 9, 10, 18, 19]);
        assert_eq!(light.next_green(1), 8);
        assert_eq!(light.next_green(8), 8);
        assert_eq!(light.next_green(11), 18);
        for tick in 0..100 {
            let next = light.next_green(tick);
            assert!(light.is_green(next) && next >= tick && (tick..next).all(|t| !light.is_green(t)));
        }
    }

    #[test]
    fn bad_traffic_is_refused_naming_the_field() {
        let zone = "[[traffic.zones]]\nregion = [-1.0, 0.0, -0.9, 0.5]\nrate = 0.1\n";
        let cases = [
            ("[traffic]\nheading_noise = -0.1\n", "traffic.heading_noise: -0.1"),
            ("[traffic]\nexit_probability = 1.5\n", "traffic.exit_probability: 1.5"),
            ("[traffic]\nid_switch_probability = -0.01\n", "traffic.id_switch_probability: -0.01"),
            ("[traffic]\nexit_region = [-1.0, -2.0, 1.0, 1.0]\n", "traffic.exit_region"),
            ("[traffic]\nexit_region = [0.5, -1.0, 0.5, 1.0]\n", "traffic.exit_region"),
            (
                "[traffic]\ninitial = [3, 3]\n",
                "traffic.initial: [3, 3] is out of range: left out without traffic.zones",
            ),
            (&format!("[traffic]\ninitial = [4, 2]\n{zone}"), "traffic.initial: min 4 is above max 2"),
            ("[[traffic.zones]]\nregion = [-1.0, 0.0, -0.9, 0.5]\nrate = 1.5\n", "traffic.zones[0].rate: 1.5"),
            ("[[traffic.zones]]\nregion = [-1.2, 0.0, -0.9, 0.5]\nrate = 0.1\n", "traffic.zones[0].region"),
            ("[[traffic.zones]]\nregion = [-0.8, 0.0, -0.9, 0.5]\nrate = 0.1\n", "traffic.zones[0].region"),
            ("[[traffic.zones]]\nrate = 0.1\n", "missing field `region`"),
            (&format!("{zone}platoon = [0, 2]\n"), "traffic.zones[0].platoon: 0"),
            (&format!("{zone}platoon = [1, 500]\n"), "traffic.zones[0].platoon: 500"),
            (&format!("{zone}platoon_gap = 0\n"), "traffic.zones[0].platoon_gap: 0"),
            (&format!("{zone}heading = [1.0, 0.5]\n"), "traffic.zones[0].heading: min 1 is above max 0.5"),
            (&format!("{zone}speed = [0.0, 0.1]\n"), "traffic.zones[0].speed: 0"),
            (&format!("{zone}stop_probability = 2.0\n"), "traffic.zones[0].stop_probability: 2"),
            (&format!("{zone}speed_noise = -1.0\n"), "traffic.zones[0].speed_noise: -1"),
            (&format!("{zone}light = {{ period = 10, green = 11 }}\n"), "traffic.zones[0].light.green: 11"),
            (&format!("{zone}light = {{ period = 10, green = 0 }}\n"), "traffic.zones[0].light.green: 0"),
            (&format!("{zone}light = {{ period = 10, green = 5, phase = 10 }}\n"), "traffic.zones[0].light.phase: 10"),
            (&format!("{zone}colour = 3\n"), "colour"),
            (&format!("[traffic]\nexit_region = [-1.0, -0.4, 1.0, 0.4]\n{zone}"), "traffic.zones[0].region"),
        ];
        for (text, expected) in cases {
            let message = ScenarioConfig::from_toml_str(text).unwrap_err().to_string();
            assert!(message.contains(expected), "{text:?} gave {message:?}, expected {expected:?}");
        }
    }
}
