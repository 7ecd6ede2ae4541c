//! What a search returns: database items by id, with their score.

use serde::{Deserialize, Serialize};

/// An item's id in an index: its 0-based position in insertion order. 32 bits hold four billion
/// images, far beyond one machine's index (a country is tens of millions); every stage uses this
/// one width.
pub type ItemId = u32;

/// One search result: an item id and its score (inner product of L2-normalised descriptors, or a
/// re-ranked score; higher is better).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hit {
    pub id: ItemId,
    pub score: f32,
}
