//! A database image and where it was taken.

use serde::{Deserialize, Serialize};

/// One database image as every stage names it: the index stores it, the locator returns it, the
/// service shows it. Ids are stable strings (e.g. the path relative to the dataset root).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Place {
    pub id: String,
    /// The image file, as given when the image was indexed.
    pub path: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
    /// Camera heading, degrees clockwise from north. (`heading` is the name index format 1 used.)
    #[serde(default, skip_serializing_if = "Option::is_none", alias = "heading")]
    pub heading_deg: Option<f64>,
    /// Frame number, for sequence databases (a traverse without GPS).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<i64>,
}

impl Place {
    pub fn new(id: impl Into<String>, path: impl Into<String>) -> Self {
        Place { id: id.into(), path: path.into(), lat: None, lon: None, heading_deg: None, frame: None }
    }

    /// Latitude and longitude when both are known and valid.
    pub fn lat_lon(&self) -> Option<(f64, f64)> {
        match (self.lat, self.lon) {
            (Some(la), Some(lo)) if la.is_finite() && lo.is_finite() && la.abs() <= 90.0 && lo.abs() <= 180.0 => Some((la, lo)),
            _ => None,
        }
    }
}

/// One retrieved database image: the place as the index stores it, where it ranked and how well.
/// The locator returns these and the service answers with them, so a place's fields travel once.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Match {
    /// 1-based rank.
    pub rank: usize,
    /// Position of the item in the index (stable: items are only appended).
    pub ordinal: crate::ItemId,
    #[serde(flatten)]
    pub place: Place,
    /// Similarity to the query (inner product of L2-normalised descriptors, or a re-ranked
    /// score; higher is better).
    pub score: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_old_heading_name() {
        let p: Place = serde_json::from_str(r#"{"id":"a","path":"a.jpg","heading":90.0}"#).unwrap();
        assert_eq!(p.heading_deg, Some(90.0));
        assert!(serde_json::to_string(&p).unwrap().contains("heading_deg"));
        assert_eq!(Place { lat: Some(95.0), lon: Some(0.0), ..p.clone() }.lat_lon(), None);
    }
}
