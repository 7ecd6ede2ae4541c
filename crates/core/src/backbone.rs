//! Backbone names and the maps they offer, in one place: the pipeline grammar, the extraction
//! code and the evaluation runner all ask these types instead of matching names themselves.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::features::Mode;

/// A backbone network by vpr name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum BackboneKind {
    #[serde(rename = "effnet-lite0")]
    EffnetLite0,
    #[serde(rename = "effnet-lite2")]
    EffnetLite2,
    #[serde(rename = "xfeat")]
    Xfeat,
}

/// Which map of a backbone local features come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Layer {
    /// EfficientNet stride-16 activations, every cell a candidate (DELF-style).
    S16,
    /// XFeat's dense stride-8 descriptors, ranked by reliability.
    S8,
    /// XFeat keypoints (detectAndCompute).
    Keypoints,
}

impl Layer {
    /// Dense cells or detected keypoints.
    pub fn mode(self) -> Mode {
        match self {
            Layer::Keypoints => Mode::Sparse,
            Layer::S16 | Layer::S8 => Mode::Dense,
        }
    }

    /// The short name used in pipeline strings.
    pub fn name(self) -> &'static str {
        match self {
            Layer::S16 => "s16",
            Layer::S8 => "s8",
            Layer::Keypoints => "kp",
        }
    }

    pub fn parse(s: &str) -> Option<Layer> {
        match s {
            "s16" => Some(Layer::S16),
            "s8" => Some(Layer::S8),
            "kp" => Some(Layer::Keypoints),
            _ => None,
        }
    }
}

impl BackboneKind {
    pub const ALL: [BackboneKind; 3] = [BackboneKind::EffnetLite0, BackboneKind::EffnetLite2, BackboneKind::Xfeat];

    /// The vpr name (`effnet-lite0`, ...), used in pipeline strings, file names and reports.
    pub fn name(self) -> &'static str {
        match self {
            BackboneKind::EffnetLite0 => "effnet-lite0",
            BackboneKind::EffnetLite2 => "effnet-lite2",
            BackboneKind::Xfeat => "xfeat",
        }
    }

    /// The maps this backbone offers, the default first.
    pub fn layers(self) -> &'static [Layer] {
        match self {
            BackboneKind::EffnetLite0 | BackboneKind::EffnetLite2 => &[Layer::S16],
            BackboneKind::Xfeat => &[Layer::Keypoints, Layer::S8],
        }
    }

    /// The layer a pipeline uses when it names none.
    pub fn default_layer(self) -> Layer {
        self.layers()[0]
    }

    /// `layer` if this backbone has it, else its default: so a preset written for one backbone
    /// (`s16`) runs on another (XFeat keypoints).
    pub fn layer_or_default(self, layer: Layer) -> Layer {
        if self.layers().contains(&layer) {
            layer
        } else {
            self.default_layer()
        }
    }

    /// Channels of the local descriptors of `layer` (the dimension before any local PCA).
    pub fn channels(self, layer: Layer) -> Option<usize> {
        match (self, layer) {
            (BackboneKind::EffnetLite0, Layer::S16) => Some(112),
            (BackboneKind::EffnetLite2, Layer::S16) => Some(120),
            (BackboneKind::Xfeat, Layer::Keypoints | Layer::S8) => Some(64),
            _ => None,
        }
    }

    /// An error message unless this backbone has `layer`.
    pub fn check_layer(self, layer: Layer) -> Result<(), String> {
        if self.layers().contains(&layer) {
            Ok(())
        } else {
            let have: Vec<&str> = self.layers().iter().map(|l| l.name()).collect();
            Err(format!("{} has no {} map (it has {})", self.name(), layer.name(), have.join(", ")))
        }
    }
}

impl fmt::Display for BackboneKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BackboneKind {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        Ok(match name.trim() {
            "effnet-lite0" | "lite0" => BackboneKind::EffnetLite0,
            "effnet-lite2" | "lite2" => BackboneKind::EffnetLite2,
            "xfeat" => BackboneKind::Xfeat,
            other => return Err(format!("unknown backbone {other:?} (known: effnet-lite0, effnet-lite2, xfeat)")),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_layers_follow_the_backbone() {
        for k in BackboneKind::ALL {
            assert_eq!(k.name().parse::<BackboneKind>().unwrap(), k);
            assert!(k.check_layer(k.default_layer()).is_ok());
        }
        assert!("resnet".parse::<BackboneKind>().is_err());
        assert_eq!(BackboneKind::Xfeat.layer_or_default(Layer::S16), Layer::Keypoints);
        assert_eq!(BackboneKind::Xfeat.layer_or_default(Layer::S8), Layer::S8);
        assert_eq!(BackboneKind::EffnetLite2.layer_or_default(Layer::Keypoints), Layer::S16);
        assert!(BackboneKind::EffnetLite0.check_layer(Layer::S8).unwrap_err().contains("no s8"));
        assert_eq!(Layer::Keypoints.mode(), Mode::Sparse);
    }
}
