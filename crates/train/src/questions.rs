//! Scene questions: planner training rows that ask where an object is in the frame and
//! answer with the region the recorded simulator state puts it in ("where is the red
//! cube" → "in the middle compartment").
//!
//! The planner's command targets follow mostly from the instruction and the history; the
//! few words only the frame decides (which compartment an object starts in) have a few
//! dozen training scenes each, and a planner learns those scenes rather than reading
//! them. Every decision frame of every episode shows where its objects are, so questions
//! about them give the tower and backbone thousands of scenes in which the object named
//! in the prompt must be found in the image — the co-training on visual questions that
//! π0.5 starts from, built here from the datasets' own `observation.environment_state`.
//!
//! What a region is belongs to the scene, so it is a file (`train.planner.scene_questions`,
//! e.g. `configs/scene.robocerebra-mini.toml`): boxes in the simulator frame, each
//! optionally visible only while a feature (a drawer's opening) is above a value. Objects
//! are read from the environment state's names: every `<id>_x`, `<id>_y`, `<id>_z` triple
//! is an object called `<id>` with underscores as spaces, held while `holds_<id>` is set.

use std::path::Path;

use serde::Deserialize;
use sparkvla_data::Dataset;
use sparkvla_data::keys::OBS_ENV_STATE;
use sparkvla_data::labels::jitter::splitmix64;
use sparkvla_data::loader::DecisionSample;
use sparkvla_data::stats::QuantileNormalizer;

use crate::corpus::Corpus;
use crate::error::{Result, TrainError};

/// A scene-question file: the regions of the scene and the answers outside them.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneQuestions {
    /// The answer for an object in no region and not held ("on the table").
    pub elsewhere: String,
    /// The answer for an object held by the gripper ("in the hand").
    pub held: String,
    /// Regions, tested in order; the first that holds the object answers.
    pub regions: Vec<Region>,
}

/// An axis-aligned box of the scene, in the simulator frame of the environment state.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// The answer for an object inside it ("in the left drawer").
    pub answer: String,
    /// `[min, max]` along `x`.
    pub x: [f64; 2],
    /// `[min, max]` along `y`.
    pub y: [f64; 2],
    /// `[min, max]` along `z`.
    pub z: [f64; 2],
    /// An environment feature that must reach `shown_above` for the cameras to see inside
    /// (a drawer's opening); an object inside while it does not is never asked about.
    #[serde(default)]
    pub shown_by: Option<String>,
    /// The value `shown_by` must reach.
    #[serde(default)]
    pub shown_above: f64,
}

impl SceneQuestions {
    /// Reads and checks a scene-question file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        let questions: Self =
            toml::from_str(&text).map_err(|e| TrainError::config(path, e.message().to_owned()))?;
        if questions.regions.is_empty() {
            return Err(TrainError::config(path, "names no `regions`"));
        }
        for region in &questions.regions {
            if region.answer.trim().is_empty() {
                return Err(TrainError::config(path, "a region has an empty `answer`"));
            }
            if region.shown_by.is_none() && region.shown_above != 0.0 {
                return Err(TrainError::config(
                    path,
                    format!("region \"{}\" sets `shown_above` without `shown_by`", region.answer),
                ));
            }
            for (axis, [low, high]) in [("x", region.x), ("y", region.y), ("z", region.z)] {
                if !(low < high) {
                    return Err(TrainError::config(
                        path,
                        format!("region \"{}\": `{axis}` = [{low}, {high}] is empty", region.answer),
                    ));
                }
            }
        }
        Ok(questions)
    }

    /// Every text a question or an answer can be, for the word-level tokenizer's vocabulary.
    pub fn texts(&self, objects: &[String]) -> Vec<String> {
        let mut texts: Vec<String> = objects.iter().map(|o| question(o)).collect();
        texts.push(self.elsewhere.clone());
        texts.push(self.held.clone());
        texts.extend(self.regions.iter().map(|r| r.answer.clone()));
        texts
    }

    /// The questions bound to one dataset's environment-state names.
    pub fn bind(&self, names: &[String], dataset: &Path, source: &Path) -> Result<BoundQuestions> {
        let index = |name: &str| names.iter().position(|n| n == name);
        let objects: Vec<SceneObject> = names
            .iter()
            .filter_map(|n| n.strip_suffix("_x"))
            .filter_map(|id| {
                Some(SceneObject {
                    name: id.replace('_', " "),
                    position: [
                        index(&format!("{id}_x"))?,
                        index(&format!("{id}_y"))?,
                        index(&format!("{id}_z"))?,
                    ],
                    held: index(&format!("holds_{id}")),
                })
            })
            .collect();
        if objects.is_empty() {
            return Err(TrainError::config(
                dataset,
                format!(
                    "its `observation.environment_state` names no object (`<id>_x`, `<id>_y`, `<id>_z`), \
                     which the scene questions of {} ask about",
                    source.display()
                ),
            ));
        }
        let regions = self
            .regions
            .iter()
            .map(|region| {
                let shown_by = match &region.shown_by {
                    Some(feature) => Some(index(feature).ok_or_else(|| {
                        TrainError::config(
                            dataset,
                            format!(
                                "its `observation.environment_state` has no `{feature}`, which region \"{}\" of {} is shown by",
                                region.answer,
                                source.display()
                            ),
                        )
                    })?),
                    None => None,
                };
                Ok(BoundRegion { region: region.clone(), shown_by })
            })
            .collect::<Result<_>>()?;
        Ok(BoundQuestions { objects, regions, elsewhere: self.elsewhere.clone(), held: self.held.clone() })
    }
}

/// The question asked about `object`.
pub fn question(object: &str) -> String {
    format!("where is the {object}")
}

#[derive(Clone, Debug)]
struct SceneObject {
    name: String,
    position: [usize; 3],
    held: Option<usize>,
}

#[derive(Clone, Debug)]
struct BoundRegion {
    region: Region,
    shown_by: Option<usize>,
}

/// [`SceneQuestions`] resolved against one dataset's environment-state layout.
#[derive(Clone, Debug)]
pub struct BoundQuestions {
    objects: Vec<SceneObject>,
    regions: Vec<BoundRegion>,
    elsewhere: String,
    held: String,
}

impl BoundQuestions {
    /// The object names, in the order of the environment state.
    pub fn objects(&self) -> Vec<String> {
        self.objects.iter().map(|o| o.name.clone()).collect()
    }

    /// The environment dimensions that flag an object as held.
    fn held_flags(&self) -> impl Iterator<Item = usize> + '_ {
        self.objects.iter().filter_map(|o| o.held)
    }

    /// Where each object is in `environment` (the simulator state, unnormalised), or
    /// `None` for one the cameras cannot see (inside a region not shown).
    pub fn answers(&self, environment: &[f32]) -> Vec<Option<String>> {
        self.objects
            .iter()
            .map(|object| {
                if object.held.is_some_and(|i| environment[i] > 0.5) {
                    return Some(self.held.clone());
                }
                let p = object.position.map(|i| f64::from(environment[i]));
                let inside = |r: &Region| {
                    [r.x, r.y, r.z].iter().zip(p).all(|(&[low, high], v)| (low..=high).contains(&v))
                };
                match self.regions.iter().find(|b| inside(&b.region)) {
                    Some(b) => {
                        let shown =
                            b.shown_by.is_none_or(|i| f64::from(environment[i]) >= b.region.shown_above);
                        shown.then(|| b.region.answer.clone())
                    }
                    None => Some(self.elsewhere.clone()),
                }
            })
            .collect()
    }

    /// One question and its answer about the frame of `environment`; `None` when the
    /// cameras see no object. `draw` picks an answer among those the frame gives, then an
    /// object with it: most objects are on the table in most frames, and drawn by object
    /// the rows would teach that answer and little else.
    pub fn ask(&self, environment: &[f32], draw: u64) -> Option<(String, String)> {
        let visible: Vec<(usize, String)> = self
            .answers(environment)
            .into_iter()
            .enumerate()
            .filter_map(|(i, answer)| answer.map(|a| (i, a)))
            .collect();
        let mut answers: Vec<&str> = visible.iter().map(|(_, a)| a.as_str()).collect();
        answers.sort_unstable();
        answers.dedup();
        let answer = *answers.get((draw % answers.len().max(1) as u64) as usize)?;
        let objects: Vec<usize> = visible.iter().filter(|(_, a)| a == answer).map(|&(i, _)| i).collect();
        let object = objects[(splitmix64(draw) % objects.len() as u64) as usize];
        Some((question(&self.objects[object].name), answer.to_owned()))
    }
}

/// Whether the training row of `sample_id` is a question (chance `share`), and the draw
/// that picks its answer and object ([`BoundQuestions::ask`]): fixed by the run's seed, so
/// a resumed run asks as it started.
pub fn draw(sample_id: u64, seed: u64, share: f64) -> Option<u64> {
    let h = splitmix64(sample_id ^ splitmix64(seed ^ 0x5ce7e));
    let unit = (h >> 11) as f64 / (1u64 << 53) as f64;
    (unit < share).then(|| splitmix64(h))
}

/// The names of a dataset's `observation.environment_state` dimensions (a list, or a dict
/// holding one list, as LeRobot writes names); empty when it records none. Names that do
/// not match the feature's width are refused: a question would read the wrong column.
pub fn environment_names(dataset: &Dataset) -> Result<Vec<String>> {
    let Some(feature) = dataset.info().features.get(OBS_ENV_STATE) else { return Ok(Vec::new()) };
    let list = match &feature.names {
        serde_json::Value::Object(map) if map.len() == 1 => map.values().next().cloned().unwrap_or_default(),
        other => other.clone(),
    };
    let names: Vec<String> = list
        .as_array()
        .map(|names| names.iter().filter_map(|n| n.as_str().map(str::to_owned)).collect())
        .unwrap_or_default();
    if names.len() != dataset.environment_dim() {
        return Err(TrainError::config(
            dataset.root().join("meta/info.json"),
            format!(
                "`{OBS_ENV_STATE}` names {} dimensions of its {}",
                names.len(),
                dataset.environment_dim()
            ),
        ));
    }
    Ok(names)
}

/// The question rows of a planner phase over one corpus: the file bound to each dataset,
/// and the run's normaliser to read positions in metres.
#[derive(Clone, Debug)]
pub struct QuestionRows {
    by_dataset: Vec<BoundQuestions>,
    normalizer: QuantileNormalizer,
    /// Each dimension's normalised value of 0.5, where a held flag switches.
    flag_threshold: Vec<f32>,
    share: f64,
    seed: u64,
}

impl QuestionRows {
    /// Binds `questions` (read from `source`) to every dataset of `corpus`.
    pub fn new(
        questions: &SceneQuestions,
        source: &Path,
        corpus: &Corpus,
        share: f64,
        seed: u64,
    ) -> Result<Self> {
        let normalizer = corpus.stats.as_ref().and_then(|s| s.environment()).ok_or_else(|| {
            TrainError::config(
                &corpus.dir,
                "scene questions need the run's statistics of `observation.environment_state`, which its datasets do not record",
            )
        })?;
        let by_dataset = corpus
            .datasets
            .iter()
            .map(|d| questions.bind(&environment_names(d)?, d.root(), source))
            .collect::<Result<_>>()?;
        let mut flag_threshold = vec![0.5; normalizer.dim()];
        normalizer.normalize(&mut flag_threshold);
        Ok(Self { by_dataset, normalizer, flag_threshold, share, seed })
    }

    /// The question and answer that replace `sample`'s command row, if it is one of the
    /// share asked (`always` asks every row that shows an object, as validation does).
    pub fn ask(&self, sample: &DecisionSample, always: bool) -> Option<(String, String)> {
        let share = if always { 1.0 } else { self.share };
        let draw = draw(sample.sample.sample_id.0, self.seed, share)?;
        self.ask_frame(sample.sample.dataset_index.0 as usize, &sample.environment, draw)
    }

    /// A question about a frame of dataset `dataset` whose normalised simulator state is
    /// `normalised`.
    fn ask_frame(&self, dataset: usize, normalised: &[f32], draw: u64) -> Option<(String, String)> {
        let questions = self.by_dataset.get(dataset)?;
        if normalised.len() != self.normalizer.dim() {
            return None;
        }
        // Positions come back from the normalised state, clamped to the run's 1–99 % range
        // (a box edge beyond it sees the range's end). A held flag is read before the
        // round trip: for an object held in under 1 % of the frames both quantiles are 0,
        // and only the clamped value still tells held from not.
        let mut environment = normalised.to_vec();
        self.normalizer.unnormalize(&mut environment);
        for i in questions.held_flags() {
            environment[i] = if normalised[i] >= self.flag_threshold[i] { 1.0 } else { 0.0 };
        }
        questions.ask(&environment, draw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> SceneQuestions {
        toml::from_str(
            r#"
            elsewhere = "on the table"
            held = "in the hand"
            [[regions]]
            answer = "in the left compartment"
            x = [-0.35, -0.25]
            y = [-0.2, -0.05]
            z = [0.0, 0.1]
            [[regions]]
            answer = "in the left drawer"
            x = [0.05, 0.2]
            y = [0.0, 0.3]
            z = [0.0, 0.1]
            shown_by = "drawer_left_opening"
            shown_above = 0.08
            "#,
        )
        .unwrap()
    }

    fn names() -> Vec<String> {
        ["red_cube_x", "red_cube_y", "red_cube_z", "green_cylinder_x", "green_cylinder_y", "green_cylinder_z"]
            .into_iter()
            .chain(["drawer_left_opening", "holds_red_cube"])
            .map(String::from)
            .collect()
    }

    #[test]
    fn objects_come_from_the_environment_names_and_regions_answer_in_order() {
        let bound = scene().bind(&names(), Path::new("d"), Path::new("s")).unwrap();
        assert_eq!(bound.objects(), ["red cube", "green cylinder"]);
        // Red in the left compartment, green on the table, drawer closed, nothing held.
        let env = [-0.3, -0.1, 0.03, 0.0, 0.1, 0.025, 0.0, 0.0];
        assert_eq!(
            bound.answers(&env),
            [Some("in the left compartment".into()), Some("on the table".into())]
        );
        // Held wins over any region.
        let held = [-0.3, -0.1, 0.03, 0.0, 0.1, 0.025, 0.0, 1.0];
        assert_eq!(bound.answers(&held)[0].as_deref(), Some("in the hand"));
    }

    #[test]
    fn an_object_in_a_closed_drawer_is_never_asked_about() {
        let bound = scene().bind(&names(), Path::new("d"), Path::new("s")).unwrap();
        let closed = [0.1, 0.2, 0.035, 0.0, 0.1, 0.025, 0.0, 0.0];
        assert_eq!(bound.answers(&closed)[0], None);
        for draw in 0..8 {
            let (q, a) = bound.ask(&closed, draw).unwrap();
            assert_eq!((q.as_str(), a.as_str()), ("where is the green cylinder", "on the table"));
        }
        // Each answer the frame gives is asked as often, however many objects share one.
        let scene = [-0.3, -0.1, 0.03, 0.0, 0.1, 0.025, 0.0, 0.0];
        let asked: Vec<String> = (0..1000).map(|d| bound.ask(&scene, d).unwrap().1).collect();
        let in_tray = asked.iter().filter(|a| a.as_str() == "in the left compartment").count();
        assert!((400..600).contains(&in_tray), "{in_tray}");
        let open = [0.1, 0.05, 0.035, 0.0, 0.1, 0.025, 0.15, 0.0];
        assert_eq!(bound.answers(&open)[0].as_deref(), Some("in the left drawer"));
    }

    #[test]
    fn a_rarely_held_object_still_reads_as_held_after_normalisation() {
        let bound = scene().bind(&names(), Path::new("d"), Path::new("s")).unwrap();
        // Quantiles of a run where the red cube is held in under 1 % of the frames.
        let q01 = vec![-0.4, -0.3, 0.0, -0.4, -0.3, 0.0, 0.0, 0.0];
        let q99 = vec![0.4, 0.3, 0.2, 0.4, 0.3, 0.2, 0.15, 0.0];
        let normalizer = QuantileNormalizer::new(q01, q99);
        let rows = QuestionRows {
            by_dataset: vec![bound],
            flag_threshold: {
                let mut t = vec![0.5; 8];
                normalizer.normalize(&mut t);
                t
            },
            normalizer,
            share: 1.0,
            seed: 7,
        };
        for (held, expected) in [(1.0, "in the hand"), (0.0, "in the left compartment")] {
            let mut env = vec![-0.3, -0.1, 0.03, 0.0, 0.1, 0.025, 0.0, held];
            rows.normalizer.normalize(&mut env);
            let (_, answer) =
                (0..64).filter_map(|d| rows.ask_frame(0, &env, d)).find(|(q, _)| q.contains("red")).unwrap();
            assert_eq!(answer, expected);
        }
    }

    #[test]
    fn binding_names_what_the_dataset_lacks() {
        let no_objects = ["drawer_left_opening".to_owned()];
        let e = scene().bind(&no_objects, Path::new("demos"), Path::new("scene.toml")).unwrap_err();
        assert!(e.to_string().contains("names no object"), "{e}");
        let no_drawer: Vec<String> = names().into_iter().filter(|n| n != "drawer_left_opening").collect();
        let e = scene().bind(&no_drawer, Path::new("demos"), Path::new("scene.toml")).unwrap_err();
        assert!(e.to_string().contains("no `drawer_left_opening`"), "{e}");
    }

    #[test]
    fn the_share_of_questions_follows_the_setting() {
        let count = |share| (0..20_000u64).filter(|&id| draw(id, 7, share).is_some()).count();
        assert_eq!(count(0.0), 0);
        assert_eq!(count(1.0), 20_000);
        let quarter = count(0.25) as f64 / 20_000.0;
        assert!((quarter - 0.25).abs() < 0.02, "{quarter}");
        // Another seed asks other rows.
        let same =
            (0..1000u64).filter(|&id| draw(id, 7, 0.5).is_some() == draw(id, 8, 0.5).is_some()).count();
        assert!(same < 600, "{same}");
    }

    #[test]
    fn the_shipped_file_reads_and_binds_to_the_suite() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/scene.robocerebra-mini.toml");
        let questions = SceneQuestions::load(&path).unwrap();
        let suite: Vec<String> = ["red_cube", "blue_cube", "green_cylinder", "yellow_cylinder"]
            .iter()
            .flat_map(|id| ["x", "y", "z"].map(|a| format!("{id}_{a}")))
            .chain(["drawer_left_opening", "drawer_right_opening"].map(String::from))
            .chain(
                ["red_cube", "blue_cube", "green_cylinder", "yellow_cylinder"]
                    .map(|id| format!("holds_{id}")),
            )
            .collect();
        let bound = questions.bind(&suite, Path::new("d"), &path).unwrap();
        let mut env = vec![0.0f32; suite.len()];
        // The red cube resting in the middle compartment's centre (the suite's geometry).
        env[..3].copy_from_slice(&[-0.18, -0.12, 0.031]);
        env[3..6].copy_from_slice(&[-0.2, 0.1, 0.025]);
        assert_eq!(bound.answers(&env)[0].as_deref(), Some("in the middle compartment"));
        assert_eq!(bound.answers(&env)[1].as_deref(), Some("on the table"));
    }
}
