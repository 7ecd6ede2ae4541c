//! The dataset manifest: which images form the database and the queries, where each was taken,
//! and (when the dataset ships it) the authors' own list of correct matches.

use std::path::Path;

use serde::{Deserialize, Serialize};
use vpr_geo::Position;

use crate::error::{DatasetError, Result};

/// One image. `path` is relative to the dataset directory (the imported folder or the folder of
/// the manifest file), using `/` separators.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Item {
    pub path: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position: Option<Position>,
    /// Camera heading in degrees clockwise from north (or from the panorama's origin).
    #[serde(default, skip_serializing_if = "Option::is_none", alias = "yaw_deg")]
    pub heading_deg: Option<f32>,
    /// Images cut from one street-view panorama share this id (and their position).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub panorama_id: Option<String>,
    /// Panoramas declared to be the same capture as this one (listed twice by the source):
    /// a leave-one-out query must not be matched to them either.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub same_as: Vec<String>,
    /// Capture time as written by the dataset (format varies; kept verbatim).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time: Option<String>,
}

impl Item {
    /// An item with only a path.
    pub fn new(path: impl Into<String>) -> Self {
        Self { path: path.into(), position: None, heading_deg: None, panorama_id: None, same_as: Vec::new(), time: None }
    }

    /// Builder-style position setter.
    pub fn at(mut self, position: Position) -> Self {
        self.position = Some(position);
        self
    }
}

/// Explicit ground truth: for each query (by index), the database indices that count as correct.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Positives {
    /// One list regardless of any distance threshold (VPR-Bench lists, correspondence files).
    Fixed(Vec<Vec<usize>>),
    /// The authors' lists for given thresholds (Daejeon520's annotations/D.csv).
    PerThreshold(Vec<ThresholdPositives>),
}

/// Positives annotated for one distance threshold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThresholdPositives {
    pub threshold: f64,
    pub positives: Vec<Vec<usize>>,
}

impl Positives {
    /// The annotated lists that apply at threshold `d`: the fixed list, or the list annotated for
    /// exactly `d` (to 1e-9). `None` when the annotation does not cover `d`.
    pub fn at(&self, d: f64) -> Option<&[Vec<usize>]> {
        match self {
            Positives::Fixed(p) => Some(p),
            Positives::PerThreshold(v) => {
                v.iter().find(|t| (t.threshold - d).abs() < 1e-9).map(|t| t.positives.as_slice())
            }
        }
    }

    /// All lists with their threshold (`None` for a fixed list).
    pub fn lists(&self) -> Vec<(Option<f64>, &[Vec<usize>])> {
        match self {
            Positives::Fixed(p) => vec![(None, p.as_slice())],
            Positives::PerThreshold(v) => v.iter().map(|t| (Some(t.threshold), t.positives.as_slice())).collect(),
        }
    }
}

/// A retrieval benchmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    pub name: String,
    pub db: Vec<Item>,
    pub queries: Vec<Item>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub positives: Option<Positives>,
    /// The dataset's own positive distance (Patch-NetVLAD's `posDistThr`, a sequence's frame
    /// tolerance), in the unit of its positions; a hint for callers, not used implicitly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub default_threshold: Option<f64>,
    /// A single-capture set evaluated leave-one-out: `queries` are the database images themselves
    /// (same order), and each is matched against all the others except its own panorama and the
    /// panoramas declared identical (see [`crate::protocol`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub leave_one_out: bool,
}

impl Dataset {
    /// Check internal consistency: positions valid, positives index real images, one positive
    /// list per query. Importers call this before returning.
    pub fn validate(&self) -> Result<()> {
        if self.leave_one_out && self.queries != self.db {
            return Err(DatasetError::Invalid(format!(
                "{}: a leave-one-out dataset's queries must be its database images ({} queries, {} database images)",
                self.name,
                self.queries.len(),
                self.db.len()
            )));
        }
        for (kind, items) in [("database", &self.db), ("query", &self.queries)] {
            for (i, it) in items.iter().enumerate() {
                if let Some(p) = &it.position {
                    p.validate().map_err(|e| DatasetError::Invalid(format!("{kind} item {i} ({}): {e}", it.path)))?;
                }
            }
        }
        if let Some(pos) = &self.positives {
            for (d, lists) in pos.lists() {
                let at = d.map(|d| format!(" at {d}")).unwrap_or_default();
                if lists.len() != self.queries.len() {
                    return Err(DatasetError::Invalid(format!(
                        "{}: {} positive lists{at} for {} queries",
                        self.name,
                        lists.len(),
                        self.queries.len()
                    )));
                }
                for (q, l) in lists.iter().enumerate() {
                    if let Some(&bad) = l.iter().find(|&&i| i >= self.db.len()) {
                        return Err(DatasetError::Invalid(format!(
                            "{}: query {q} lists positive {bad}{at}, but the database has {} images",
                            self.name,
                            self.db.len()
                        )));
                    }
                }
            }
        }
        Ok(())
    }

    /// Write the manifest as JSON (atomically, so readers never see half a file).
    pub fn save_json(&self, path: &Path) -> Result<()> {
        let bytes = serde_json::to_vec(self).map_err(|e| DatasetError::format(path, e.to_string()))?;
        vpr_data::write_atomic(path, &bytes).map_err(|e| DatasetError::io(path, e))
    }

    /// Read a JSON manifest written by [`Dataset::save_json`] (or by hand) and validate it.
    pub fn load_json(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
        let ds: Dataset = serde_json::from_slice(&bytes)
            .map_err(|e| DatasetError::parse(path, e.line() as u64, format!("invalid manifest: {e}")))?;
        ds.validate()?;
        Ok(ds)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Dataset {
        Dataset {
            name: "toy".into(),
            db: vec![
                Item::new("db/a.jpg").at(Position::LatLon { lat: 36.3, lon: 127.4 }),
                Item {
                    path: "db/b.jpg".into(),
                    position: Some(Position::Utm { east: 1.0, north: 2.0, zone: 52, north_hemisphere: true }),
                    heading_deg: Some(45.0),
                    panorama_id: Some("p1".into()),
                    same_as: vec!["p7".into()],
                    time: Some("2021-05".into()),
                },
                Item::new("db/c.jpg").at(Position::Frame(3)),
            ],
            queries: vec![Item::new("q/0.jpg")],
            positives: Some(Positives::PerThreshold(vec![ThresholdPositives {
                threshold: 25.0,
                positives: vec![vec![0, 2]],
            }])),
            default_threshold: Some(25.0),
            leave_one_out: false,
        }
    }

    #[test]
    fn json_round_trip() {
        let ds = sample();
        let path = std::env::temp_dir().join(format!("vpr-eval-manifest-{}.json", std::process::id()));
        ds.save_json(&path).unwrap();
        let back = Dataset::load_json(&path).unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!(back, ds);
        assert_eq!(back.positives.as_ref().unwrap().at(25.0).unwrap(), &[vec![0, 2]]);
        assert!(back.positives.as_ref().unwrap().at(10.0).is_none());
    }

    #[test]
    fn validation_catches_bad_positives_and_bad_json() {
        let mut ds = sample();
        ds.positives = Some(Positives::Fixed(vec![vec![7]]));
        assert!(ds.validate().unwrap_err().to_string().contains("positive 7"));
        ds.positives = Some(Positives::Fixed(vec![]));
        assert!(ds.validate().is_err());
        let path = std::env::temp_dir().join(format!("vpr-eval-bad-manifest-{}.json", std::process::id()));
        std::fs::write(&path, "{\"name\": \"x\",\n \"db\": 3}").unwrap();
        let err = Dataset::load_json(&path).unwrap_err().to_string();
        std::fs::remove_file(&path).ok();
        assert!(err.contains("vpr-eval-bad-manifest") && err.contains(":2:"), "{err}");
    }
}
