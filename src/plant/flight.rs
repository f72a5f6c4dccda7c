//! Takeoff and landing, as bebop_autonomy's driver offers them
//! (`bebop/takeoff` and `bebop/land`, std_msgs/Empty): the Bebop's own
//! autopilot climbs to a height on takeoff and descends to the floor on
//! land, and it ignores velocity commands while it does either or sits on
//! the floor. [`Flight`] is that state machine over a [`Plant`], so launch
//! files written for the real driver (take off, servo, land) run against
//! the simulator, and the ROS node only forwards the two topics.
//!
//! The plant's floor check is a sphere of [`QuadParams::collision_radius`]
//! around the body centre, so the drone rests with its centre just above
//! that radius ([`FlightConfig::for_plant`]); below it the plant counts a
//! crash.

use serde::{Deserialize, Serialize};

use super::controller::{BodyCommand, CommandConvention};
use super::dynamics::QuadParams;
use super::{Plant, PlantError, StepOutcome};

/// Where the drone is in its flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FlightPhase {
    /// On the floor, motors off: time passes, nothing moves, cmd_vel is
    /// ignored.
    Landed,
    /// Climbing to [`FlightConfig::takeoff_height`]; cmd_vel is ignored.
    TakingOff,
    /// In the air: cmd_vel drives the autopilot.
    Flying,
    /// Descending to the floor; cmd_vel is ignored.
    Landing,
}

/// Heights and rates of the automatic takeoff and landing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FlightConfig {
    /// Body-centre height the takeoff climbs to, m.
    pub takeoff_height: f64,
    /// Body-centre height of the drone resting on the floor, m.
    pub ground_height: f64,
    /// Fastest climb of the takeoff, m/s.
    pub climb_rate: f64,
    /// Fastest descent of the landing, m/s (it slows near the floor).
    pub descent_rate: f64,
    /// The takeoff is over within this of its height (and nearly still);
    /// the landing touches down within this of the floor, m.
    pub tolerance: f64,
}

/// Slowest descent just above the floor, m/s: the landing never stalls.
const MIN_DESCENT_RATE: f64 = 0.1;
/// Vertical speed below which a climb that reached its height is over, m/s.
const SETTLED_SPEED: f64 = 0.05;
/// Longest plant step between two height checks, s: the landing's
/// touchdown is checked often enough that the descent cannot skip past the
/// floor's tolerance into the collision radius.
const MAX_CHECK_STEP: f64 = 0.01;

impl FlightConfig {
    /// The takeoff to `takeoff_height` of a drone of `params`: rests 1 cm
    /// above its collision radius, climbs at up to 0.5 m/s, lands at up to
    /// 0.5 m/s, 2 cm tolerance.
    pub fn for_plant(params: &QuadParams, takeoff_height: f64) -> Self {
        Self {
            takeoff_height,
            ground_height: params.collision_radius + 0.01,
            climb_rate: 0.5,
            descent_rate: 0.5,
            tolerance: 0.02,
        }
    }

    /// Checks that the numbers make a flight: finite positive rates and
    /// tolerance, a takeoff height clear of the floor's tolerance.
    pub fn validate(&self) -> Result<(), PlantError> {
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(PlantError::InvalidParameter(format!("{name} must be > 0, got {v}")))
            }
        };
        positive("climb_rate", self.climb_rate)?;
        positive("descent_rate", self.descent_rate)?;
        positive("tolerance", self.tolerance)?;
        positive("ground_height", self.ground_height)?;
        if !(self.takeoff_height.is_finite() && self.takeoff_height > self.ground_height + 2.0 * self.tolerance) {
            return Err(PlantError::InvalidParameter(format!(
                "takeoff height {} m must be above the resting height {} m (+ {} m)",
                self.takeoff_height,
                self.ground_height,
                2.0 * self.tolerance
            )));
        }
        Ok(())
    }
}

/// The takeoff/land state machine of one drone.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    config: FlightConfig,
    phase: FlightPhase,
}

impl Flight {
    /// A flight in `phase` (Landed: the plant must rest at
    /// `config.ground_height`, see [`Flight::start_height`]).
    pub fn new(config: FlightConfig, phase: FlightPhase) -> Result<Self, PlantError> {
        config.validate()?;
        Ok(Self { config, phase })
    }

    pub fn phase(&self) -> FlightPhase {
        self.phase
    }

    pub fn config(&self) -> &FlightConfig {
        &self.config
    }

    /// The body-centre height a plant starting in `phase` is put at:
    /// on the floor when landed, else at the takeoff height.
    pub fn start_height(&self) -> f64 {
        match self.phase {
            FlightPhase::Landed => self.config.ground_height,
            _ => self.config.takeoff_height,
        }
    }

    /// bebop/takeoff: a landed drone starts climbing (true); in any other
    /// phase it is ignored (false), as by the real drone.
    pub fn takeoff(&mut self) -> bool {
        if self.phase == FlightPhase::Landed {
            self.phase = FlightPhase::TakingOff;
            true
        } else {
            false
        }
    }

    /// bebop/land: a flying or climbing drone starts descending (true);
    /// landed or already landing, it is ignored (false).
    pub fn land(&mut self) -> bool {
        if matches!(self.phase, FlightPhase::Flying | FlightPhase::TakingOff) {
            self.phase = FlightPhase::Landing;
            true
        } else {
            false
        }
    }

    /// Whether cmd_vel reaches the autopilot now (only while flying).
    pub fn accepts_commands(&self) -> bool {
        self.phase == FlightPhase::Flying
    }

    /// The vertical velocity command the takeoff or landing flies at body
    /// height `z`: proportional to the height left, bounded by the rates
    /// (the landing at least [`MIN_DESCENT_RATE`]); `None` while flying or
    /// landed.
    pub fn autopilot_command(&self, z: f64) -> Option<BodyCommand> {
        let c = &self.config;
        let vz = match self.phase {
            FlightPhase::TakingOff => (c.takeoff_height - z).clamp(-c.climb_rate, c.climb_rate),
            FlightPhase::Landing => -(z - c.ground_height).clamp(MIN_DESCENT_RATE.min(c.descent_rate), c.descent_rate),
            FlightPhase::Flying | FlightPhase::Landed => return None,
        };
        Some(BodyCommand::new(0.0, 0.0, vz, 0.0))
    }

    /// Advances `plant` by `dt` in the current phase: resting when landed,
    /// the automatic climb or descent (checked every
    /// [`MAX_CHECK_STEP`]) when taking off or landing, the plain dynamics
    /// when flying. A takeoff that reached its height becomes Flying (and
    /// the autopilot hovers); a landing that reached the floor settles the
    /// plant there and becomes Landed.
    pub fn step(&mut self, plant: &mut Plant, dt: f64) -> StepOutcome {
        if !(dt.is_finite() && dt > 0.0) {
            return plant.step(dt);
        }
        match self.phase {
            FlightPhase::Landed => {
                plant.rest(dt);
                match plant.crash_position() {
                    Some(position) => StepOutcome::Crashed { position },
                    None => StepOutcome::Ok,
                }
            }
            FlightPhase::Flying => plant.step(dt),
            FlightPhase::TakingOff | FlightPhase::Landing => {
                let n = (dt / MAX_CHECK_STEP).ceil().max(1.0) as usize;
                let h = dt / n as f64;
                for _ in 0..n {
                    let outcome = self.automatic_step(plant, h);
                    if outcome != StepOutcome::Ok {
                        return outcome;
                    }
                }
                StepOutcome::Ok
            }
        }
    }

    /// One short step of the automatic climb or descent.
    fn automatic_step(&mut self, plant: &mut Plant, h: f64) -> StepOutcome {
        let Some(cmd) = self.autopilot_command(plant.state().position.z) else {
            return self.step(plant, h);
        };
        plant.command(cmd, CommandConvention::Velocity);
        let outcome = plant.step(h);
        if outcome != StepOutcome::Ok {
            return outcome;
        }
        let c = self.config;
        let z = plant.state().position.z;
        match self.phase {
            FlightPhase::TakingOff
                if (z - c.takeoff_height).abs() <= c.tolerance && plant.state().velocity.z.abs() < SETTLED_SPEED =>
            {
                self.phase = FlightPhase::Flying;
                plant.command(BodyCommand::new(0.0, 0.0, 0.0, 0.0), CommandConvention::Velocity);
            }
            FlightPhase::Landing if z <= c.ground_height + c.tolerance => {
                plant.settle(c.ground_height);
                self.phase = FlightPhase::Landed;
            }
            _ => {}
        }
        StepOutcome::Ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::controller::OnboardLimits;
    use crate::plant::dynamics::QuadState;
    use crate::plant::world::{World, WorldKind};
    use nalgebra::Vector3;
    use std::f64::consts::FRAC_PI_2;

    const FRAME: f64 = 1.0 / 30.0;

    fn landed() -> (Flight, Plant) {
        let params = QuadParams::default();
        let flight = Flight::new(FlightConfig::for_plant(&params, 1.5), FlightPhase::Landed).unwrap();
        let start = QuadState::hovering_at(Vector3::new(-1.0, -2.5, flight.start_height()), FRAC_PI_2);
        let plant = Plant::new(params, OnboardLimits::default(), World::new(WorldKind::Ideal), start);
        (flight, plant)
    }

    /// Runs frames for `seconds`, sending `cmd` as cmd_vel whenever the
    /// flight accepts commands (as plant_node does); stops early once
    /// `until` holds. Returns the frames run.
    fn run(
        flight: &mut Flight,
        plant: &mut Plant,
        cmd: BodyCommand,
        seconds: f64,
        until: impl Fn(&Flight) -> bool,
    ) -> usize {
        let frames = (seconds / FRAME).round() as usize;
        for i in 0..frames {
            if until(flight) {
                return i;
            }
            if flight.accepts_commands() {
                plant.command(cmd, CommandConvention::Velocity);
            }
            assert_eq!(flight.step(plant, FRAME), StepOutcome::Ok, "phase {:?}", flight.phase());
        }
        frames
    }

    #[test]
    fn landed_drone_ignores_cmd_vel_and_keeps_still() {
        let (mut flight, mut plant) = landed();
        let before = *plant.state();
        assert!(!flight.accepts_commands());
        assert!(!flight.land(), "land on the floor is ignored");
        // cmd_vel as a servo would send it: plant_node drops it while landed.
        run(
            &mut flight,
            &mut plant,
            BodyCommand::new(0.5, 0.0, 0.5, 0.3),
            2.0,
            |_| false,
        );
        assert_eq!(flight.phase(), FlightPhase::Landed);
        assert_eq!(plant.state().position, before.position);
        assert!((plant.time() - 2.0).abs() < 1e-9, "time passes: {}", plant.time());
        assert!(!plant.crashed());
    }

    #[test]
    fn takeoff_climbs_to_the_start_height_then_obeys_cmd_vel() {
        let (mut flight, mut plant) = landed();
        assert!(flight.takeoff());
        assert!(!flight.takeoff(), "a second takeoff is ignored");
        let forward = BodyCommand::new(0.3, 0.0, 0.0, 0.0);
        let frames = run(&mut flight, &mut plant, forward, 10.0, |f| {
            f.phase() == FlightPhase::Flying
        });
        assert_eq!(flight.phase(), FlightPhase::Flying);
        let climb = frames as f64 * FRAME;
        // 1.29 m at up to 0.5 m/s: at least 2.6 s, and it gets there.
        assert!((2.5..8.0).contains(&climb), "climb took {climb} s");
        let s = *plant.state();
        assert!((s.position.z - 1.5).abs() <= 0.02, "z {}", s.position.z);
        // The climb was vertical: cmd_vel was ignored until now.
        assert!(
            (s.position.x + 1.0).abs() < 0.02 && (s.position.y + 2.5).abs() < 0.02,
            "{:?}",
            s.position
        );
        // Flying: cmd_vel moves it (forward is +y, facing the wall).
        run(&mut flight, &mut plant, forward, 2.0, |_| false);
        let y = plant.state().position.y;
        assert!(y > -2.5 + 0.3, "flew forward to y {y}");
        assert!((plant.state().position.z - 1.5).abs() < 0.1);
    }

    #[test]
    fn land_descends_to_the_floor_and_stays_there() {
        let (mut flight, mut plant) = landed();
        flight.takeoff();
        run(
            &mut flight,
            &mut plant,
            BodyCommand::new(0.0, 0.0, 0.0, 0.0),
            10.0,
            |f| f.phase() == FlightPhase::Flying,
        );
        assert!(flight.land());
        assert!(!flight.land(), "a second land is ignored");
        assert!(!flight.accepts_commands());
        let up = BodyCommand::new(0.0, 0.0, 0.5, 0.0);
        let frames = run(&mut flight, &mut plant, up, 15.0, |f| f.phase() == FlightPhase::Landed);
        assert_eq!(
            flight.phase(),
            FlightPhase::Landed,
            "still {:?} after 15 s",
            flight.phase()
        );
        let descent = frames as f64 * FRAME;
        assert!((2.5..12.0).contains(&descent), "descent took {descent} s");
        assert!(!plant.crashed(), "touched down, did not crash");
        let s = *plant.state();
        assert_eq!(s.position.z, flight.config().ground_height);
        assert_eq!(s.velocity, Vector3::zeros());
        // Landed again: cmd_vel (up) is ignored, and it can take off again.
        run(&mut flight, &mut plant, up, 1.0, |_| false);
        assert_eq!(plant.state().position.z, flight.config().ground_height);
        assert!(flight.takeoff());
        run(&mut flight, &mut plant, up, 10.0, |f| f.phase() == FlightPhase::Flying);
        assert_eq!(flight.phase(), FlightPhase::Flying);
    }

    #[test]
    fn land_during_the_climb_turns_back_down() {
        let (mut flight, mut plant) = landed();
        flight.takeoff();
        run(
            &mut flight,
            &mut plant,
            BodyCommand::new(0.0, 0.0, 0.0, 0.0),
            1.0,
            |_| false,
        );
        let z = plant.state().position.z;
        assert!(z > flight.config().ground_height + 0.1, "climbing: z {z}");
        assert!(flight.land());
        run(
            &mut flight,
            &mut plant,
            BodyCommand::new(0.0, 0.0, 0.0, 0.0),
            10.0,
            |f| f.phase() == FlightPhase::Landed,
        );
        assert_eq!(flight.phase(), FlightPhase::Landed);
        assert!(!plant.crashed());
    }

    #[test]
    fn autopilot_commands_are_bounded() {
        let params = QuadParams::default();
        let c = FlightConfig::for_plant(&params, 1.5);
        let mut f = Flight::new(c, FlightPhase::Flying).unwrap();
        assert_eq!(f.autopilot_command(1.0), None);
        f.land();
        for z in [5.0, 1.0, c.ground_height + 0.01, c.ground_height] {
            let vz = f.autopilot_command(z).unwrap().vz;
            assert!((-c.descent_rate..=-MIN_DESCENT_RATE).contains(&vz), "z {z}: vz {vz}");
        }
        let mut f = Flight::new(c, FlightPhase::Landed).unwrap();
        assert_eq!(f.autopilot_command(0.2), None);
        f.takeoff();
        assert_eq!(f.autopilot_command(0.2).unwrap().vz, c.climb_rate);
        assert!(f.autopilot_command(1.6).unwrap().vz < 0.0, "overshoot comes back down");
    }

    #[test]
    fn bad_configs_are_rejected() {
        let c = FlightConfig::for_plant(&QuadParams::default(), 1.5);
        for (what, bad) in [
            (
                "takeoff height",
                FlightConfig {
                    takeoff_height: 0.22,
                    ..c
                },
            ),
            (
                "takeoff height",
                FlightConfig {
                    takeoff_height: f64::NAN,
                    ..c
                },
            ),
            ("climb_rate", FlightConfig { climb_rate: 0.0, ..c }),
            (
                "descent_rate",
                FlightConfig {
                    descent_rate: f64::INFINITY,
                    ..c
                },
            ),
            ("tolerance", FlightConfig { tolerance: -0.1, ..c }),
        ] {
            let err = Flight::new(bad, FlightPhase::Landed).unwrap_err().to_string();
            assert!(err.contains(what), "{what}: {err}");
        }
    }
}
