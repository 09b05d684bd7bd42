//! Prompt ensembling: the query's decision is the majority vote of its prompt variants (votes > n/2).

use sentinel_core::vlm::Assessment;

use crate::config::UnparsablePolicy;
use crate::status::VlmState;

/// What one prompt variant's answer says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vote {
    /// "Overall assessment: ok".
    Ok,
    /// "Overall assessment: failure".
    Failure,
    /// An answer without a readable assessment.
    Unparsable,
    /// No answer (the request gave up).
    Unavailable,
}

impl From<Option<Assessment>> for Vote {
    fn from(assessment: Option<Assessment>) -> Vote {
        match assessment {
            Some(Assessment::Ok) => Vote::Ok,
            Some(Assessment::Failure) => Vote::Failure,
            None => Vote::Unparsable,
        }
    }
}

/// The decision of one query and whether it counts as a failure for the alarm.
///
/// The electorate n is the variants that answered (unavailable ones do not vote; unparsable ones
/// vote failure under [`UnparsablePolicy::Failure`] and abstain under `Ignore`). The query is a
/// failure when failure votes > n/2 (a tie is ok). When the failure majority needs unparsable
/// votes, or nothing readable came back, the state is `Unparsable` (flagged) rather than `Failure`.
pub fn decide(votes: &[Vote], policy: UnparsablePolicy) -> (VlmState, bool) {
    let count = |v: Vote| votes.iter().filter(|&&x| x == v).count();
    let (ok, failure, unparsable) = (count(Vote::Ok), count(Vote::Failure), count(Vote::Unparsable));
    if ok + failure + unparsable == 0 {
        return (VlmState::Unavailable, false);
    }
    let unparsable_votes = if policy == UnparsablePolicy::Failure { unparsable } else { 0 };
    if ok + failure == 0 {
        return (VlmState::Unparsable, unparsable_votes > 0);
    }
    let n = ok + failure + unparsable_votes;
    if 2 * failure > n {
        (VlmState::Failure, true)
    } else if 2 * (failure + unparsable_votes) > n {
        (VlmState::Unparsable, true)
    } else {
        (VlmState::Ok, false)
    }
}

#[cfg(test)]
mod tests {
    use super::Vote::*;
    use super::*;
    use UnparsablePolicy::{Failure as Count, Ignore};

    #[test]
    fn single_prompt() {
        assert_eq!(decide(&[Ok], Count), (VlmState::Ok, false));
        assert_eq!(decide(&[Failure], Count), (VlmState::Failure, true));
        assert_eq!(decide(&[Unparsable], Count), (VlmState::Unparsable, true));
        assert_eq!(decide(&[Unparsable], Ignore), (VlmState::Unparsable, false));
        assert_eq!(decide(&[Unavailable], Count), (VlmState::Unavailable, false));
    }

    #[test]
    fn majority_of_three() {
        assert_eq!(decide(&[Failure, Failure, Ok], Count), (VlmState::Failure, true));
        assert_eq!(decide(&[Failure, Ok, Ok], Count), (VlmState::Ok, false));
        assert_eq!(decide(&[Failure, Unparsable, Ok], Count), (VlmState::Unparsable, true));
        assert_eq!(decide(&[Failure, Unparsable, Ok], Ignore), (VlmState::Ok, false));
        assert_eq!(decide(&[Unavailable, Unavailable, Unavailable], Count), (VlmState::Unavailable, false));
    }

    #[test]
    fn ties_are_ok_and_unavailable_variants_do_not_vote() {
        assert_eq!(decide(&[Failure, Ok], Count), (VlmState::Ok, false));
        assert_eq!(decide(&[Failure, Ok, Unavailable], Count), (VlmState::Ok, false));
        assert_eq!(decide(&[Failure, Unavailable, Unavailable], Count), (VlmState::Failure, true));
    }
}
