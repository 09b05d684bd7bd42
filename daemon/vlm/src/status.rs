//! What the daemon reads: the VLM state of an episode (with its wire code) and the recorded answers.
//! The types live in `sentinel_core::vlm` (the offline tools and clients read them too).

pub use sentinel_core::vlm::{UnknownStateCode, VlmAnswer, VlmQueryRecord, VlmRecord, VlmState, VlmStatus};
