//! The simulator as an [`Environment`]: days in places, or catalogued
//! scenarios.

use mdqn_env::{
    mix_seed as mix, Action, EnvError, Environment, EpisodeInfo, GroundTruth, Observation, Outcome,
    FRAMES_PER_STEP,
};
use mdqn_frames::Frame;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{Behaviour, FramesAt};
use crate::person::Person;
use crate::place::{Place, PlaceKind};
use crate::render::{render, Scene};
use crate::scenario::{self, Scenario};
use crate::truth::ground_truth;
use crate::world::{World, DT};

/// What the simulator runs.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// Behaviour parameters.
    pub behaviour: Behaviour,
    /// Steps per episode (day), T.
    pub steps_per_episode: usize,
    /// A catalogued scenario instead of ordinary days.
    pub scenario: Option<String>,
    /// Seed; each episode derives its own.
    pub seed: u64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            behaviour: Behaviour::default(),
            steps_per_episode: 2000,
            scenario: None,
            seed: 1,
        }
    }
}

/// The social simulator. A clone is the same world, people and generator:
/// rollouts from it (see [`Simulator::step_unseen`]) explore what would
/// follow each action.
#[derive(Clone)]
pub struct Simulator {
    cfg: SimConfig,
    scenario: Option<&'static Scenario>,
    world: World,
    rng: ChaCha8Rng,
    episode: u64,
    episode_seed: u64,
    step: usize,
}

impl Simulator {
    /// A simulator; fails for an unknown scenario.
    pub fn new(cfg: SimConfig) -> Result<Simulator, EnvError> {
        let scenario = match &cfg.scenario {
            Some(n) => Some(scenario::find(n).ok_or_else(|| {
                EnvError::Other(format!(
                    "unknown scenario {n:?}; the catalogue has: {}",
                    scenario::names()
                ))
            })?),
            None => None,
        };
        Ok(Simulator {
            world: World::new(Place::new(PlaceKind::Cafeteria), 12.0),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cfg,
            scenario,
            episode: 0,
            episode_seed: 0,
            step: 0,
        })
    }

    /// The world, for inspection (tests, pictures).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world, mutable (tests).
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    /// The scenario's scripted action for the next step, if a scenario runs.
    pub fn scripted_action(&self) -> Option<Action> {
        self.scenario.map(|s| s.action(self.step + 1))
    }

    /// The ground truth of the current state.
    pub fn truth(&self) -> GroundTruth {
        ground_truth(&self.world, &self.cfg.behaviour)
    }

    /// Runs `seconds` with the robot doing `action` (the head held where it
    /// is if `still`); renders the last eight tenths if asked. Returns the
    /// frames and the handshake's raw reward, if any.
    fn run_with(
        &mut self,
        action: Action,
        seconds: f64,
        render_frames: bool,
        still: bool,
    ) -> (Vec<Frame>, Vec<Frame>, f64) {
        let b = self.cfg.behaviour.clone();
        // Where a wait turns the head is drawn apart from the world's own
        // chance, so that rollouts from one state share their futures
        // whatever the first action.
        let mut head = ChaCha8Rng::seed_from_u64(mix(self.episode_seed ^ 0x4EAD, self.step as u64));
        self.world.start_action(action, &mut head, &b);
        if still {
            self.world.robot.target = [self.world.robot.yaw, self.world.robot.pitch];
        }
        let ticks = ((seconds / DT as f64).round() as usize).max(FRAMES_PER_STEP);
        let resolve_at = (action == Action::Handshake).then_some(ticks * 6 / 10);
        self.run_ticks(ticks, render_frames, resolve_at)
    }

    /// `ticks` tenths of the world, the handshake resolved at tick
    /// `resolve_at`; the last eight drawn if asked.
    fn run_ticks(
        &mut self,
        ticks: usize,
        render_frames: bool,
        resolve_at: Option<usize>,
    ) -> (Vec<Frame>, Vec<Frame>, f64) {
        let b = self.cfg.behaviour.clone();
        let mut raw = 0.0;
        let mut snapshots: Vec<(Vec<Person>, [f32; 2], f32)> = Vec::with_capacity(FRAMES_PER_STEP);
        for t in 0..ticks {
            self.world.tick(&mut self.rng, &b);
            if resolve_at == Some(t) {
                raw = self.world.resolve_handshake(&mut self.rng, &b);
            }
            if render_frames && t + FRAMES_PER_STEP >= ticks {
                snapshots.push((
                    self.world.people.clone(),
                    [self.world.robot.yaw, self.world.robot.pitch],
                    self.world.light(),
                ));
            }
        }
        let place = &self.world.place;
        let base = mix(self.episode_seed, self.step as u64);
        let frames: Vec<(Frame, Frame)> = snapshots
            .par_iter()
            .enumerate()
            .map(|(i, (people, head, light))| {
                render(
                    &Scene {
                        place,
                        people,
                        head: *head,
                        light: *light,
                    },
                    mix(base, i as u64),
                )
            })
            .collect();
        let (gray, depth) = frames.into_iter().unzip();
        (gray, depth, raw)
    }

    /// Reseeds the generator of what happens next (rollouts from a saved
    /// world draw their futures from seeds of their own).
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// From here on the world goes its own way, without the scenario's
    /// scripted events (people appearing on cue, a person made to engage):
    /// rollouts ask what follows an action in the world the learner lives
    /// in, where nothing happens by script and no frame could foretell it.
    pub fn end_script(&mut self) {
        self.scenario = None;
    }

    /// Executes `action` without drawing frames or judging the new state
    /// (rollouts): the raw reward and the seconds the action took. A
    /// scenario's world goes on past its last scripted step.
    pub fn step_unseen(&mut self, action: Action) -> (f64, f64) {
        let (_, _, raw) = self.act(action, false);
        let raw = if action == Action::Handshake {
            raw
        } else {
            0.0
        };
        (raw, self.action_seconds(action))
    }

    /// What the reference policy, which sees the hidden world, would do now.
    pub fn reference_action(&self) -> Action {
        crate::reference::reference_action(&self.world, &self.cfg.behaviour)
    }

    /// The behaviour model's settings.
    pub fn behaviour(&self) -> &Behaviour {
        &self.cfg.behaviour
    }

    /// How long a step with an action lasts here, in seconds: the time
    /// between actions and the action's own.
    pub fn action_seconds(&self, a: Action) -> f64 {
        self.cfg.behaviour.actions.between + self.own_seconds(a)
    }

    fn own_seconds(&self, a: Action) -> f64 {
        let t = &self.cfg.behaviour.actions;
        match a {
            Action::Wait => t.wait,
            Action::Look => t.look,
            Action::Wave => t.wave,
            Action::Handshake => t.handshake,
        }
    }

    /// The time between two actions: the world goes on, the head holds;
    /// its last eight tenths drawn if asked.
    fn pause(&mut self, render_frames: bool) -> (Vec<Frame>, Vec<Frame>) {
        let ticks = (self.cfg.behaviour.actions.between / DT as f64).round() as usize;
        let reach = self.cfg.behaviour.handshake.reach as f32;
        // Pepper's basic awareness keeps a person in its nearest engagement
        // zone in view: the one a handshake could be for.
        let near = self
            .world
            .nearest()
            .filter(|p| p.distance() <= reach)
            .map(|p| p.id);
        let robot = &mut self.world.robot;
        robot.action = Action::Wait;
        robot.tracking = near;
        robot.target = [robot.yaw, robot.pitch];
        // The frames' eight tenths, when they fall here, drawn or not: the
        // world runs the same time in a rollout as in the step it explores.
        let ticks = if self.cfg.behaviour.actions.frames_at == FramesAt::Decision {
            ticks.max(FRAMES_PER_STEP)
        } else {
            ticks
        };
        let (gray, depth, _) = self.run_ticks(ticks, render_frames, None);
        (gray, depth)
    }

    /// One step: the action and the pause, in the order `actions.frames_at`
    /// says; frames drawn or not.
    fn act(&mut self, action: Action, render_frames: bool) -> (Vec<Frame>, Vec<Frame>, f64) {
        let b = self.cfg.behaviour.clone();
        if let Some(s) = self.scenario {
            s.before_step(self.step + 1, &mut self.world, &mut self.rng, &b);
        }
        let secs = self.own_seconds(action);
        let out = match b.actions.frames_at {
            FramesAt::Action => {
                self.pause(false);
                self.run_with(action, secs, render_frames, false)
            }
            FramesAt::Decision => {
                let (_, _, raw) = self.run_with(action, secs, false, false);
                let (gray, depth) = self.pause(render_frames);
                (gray, depth, raw)
            }
        };
        self.step += 1;
        out
    }
}

impl Environment for Simulator {
    fn reset(&mut self, episode: u64) -> Result<(Observation, Option<GroundTruth>), EnvError> {
        self.episode = episode;
        self.episode_seed = mix(self.cfg.seed, episode);
        self.rng = ChaCha8Rng::seed_from_u64(self.episode_seed);
        self.step = 0;
        let b = self.cfg.behaviour.clone();
        match self.scenario {
            Some(s) => {
                self.world = World::new(scenario::place_of(s), self.rng.random_range(9.0..18.0));
                s.setup(&mut self.world, &mut self.rng, &b);
                self.world.face_scene();
            }
            None => {
                // Days go round the places, at a time of day of their own.
                let kind = PlaceKind::ALL[(mix(self.cfg.seed, episode) % 3) as usize];
                self.world = World::new(Place::new(kind), self.rng.random_range(9.0..18.0));
                // A minute of life before the robot starts.
                for _ in 0..600 {
                    self.world.tick(&mut self.rng, &b);
                }
            }
        }
        // The first second: a scenario's head stays on its scene; a day's
        // begins with a wait.
        let still = self.scenario.is_some();
        let (gray, depth, _) = self.run_with(Action::Wait, 1.0, true, still);
        let obs = Observation {
            gray,
            depth,
            time: self.world.time as f64,
        };
        Ok((obs, Some(self.truth())))
    }

    fn step(&mut self, action: Action) -> Result<Outcome, EnvError> {
        let (gray, depth, raw) = self.act(action, true);
        let limit = self
            .scenario
            .map_or(self.cfg.steps_per_episode, |s| s.steps);
        Ok(Outcome {
            observation: Observation {
                gray,
                depth,
                time: self.world.time as f64,
            },
            raw_reward: if action == Action::Handshake {
                raw
            } else {
                0.0
            },
            episode_end: self.step >= limit,
            truth: Some(self.truth()),
        })
    }

    fn resume(
        &mut self,
        episode: u64,
        done: &[Action],
    ) -> Result<(Observation, Option<GroundTruth>), EnvError> {
        let first = self.reset(episode)?;
        let Some((last, rest)) = done.split_last() else {
            return Ok(first);
        };
        // The world is deterministic given the seed and the actions: replay
        // them without drawing, then draw the last step's frames.
        for &a in rest {
            self.act(a, false);
        }
        let o = self.step(*last)?;
        Ok((o.observation, o.truth))
    }

    fn info(&self) -> EpisodeInfo {
        let h = self.world.hour;
        EpisodeInfo {
            environment: "simulator".into(),
            place: Some(self.world.place.kind.name().to_string()),
            scenario: self.scenario.map(|s| s.name.to_string()),
            seed: Some(self.episode_seed as i64),
            started_at: Some(format!(
                "{:02}:{:02}",
                h as u32,
                ((h.fract()) * 60.0) as u32
            )),
        }
    }
}
