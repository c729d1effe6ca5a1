//! The one lifecycle every step runs: tool calibrations, landmark captures and verifications
//! (`session`) and the device steps (`device_step`).
//!
//! ```text
//! collecting ──► pending ──► accepted
//!     │             └──────► rejected
//!     ├──► failed    (what was missing; what was in force stays)
//!     └──► cancelled (also from pending)
//! ```
//!
//! A [`Lifecycle`] holds a step's identity, phase and result and allows only these
//! transitions; a refused one is a [`TransitionRefused`] that says what the step is and why.
//! What the result means and where it goes in force is the step's business, not this module's.

use surgnav_core::session::{StepFailure, StepPhase};

/// A lifecycle transition someone asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transition {
    /// End collecting early and compute with what was collected.
    Finish,
    Cancel,
    Accept,
    Reject,
}

/// A transition the step's phase does not allow.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", refusal_text(self))]
pub struct TransitionRefused {
    /// The step in words (`time-offset estimate`, `pivot calibration of "pointer"`).
    pub what: String,
    pub step_id: String,
    pub phase: StepPhase,
    pub transition: Transition,
}

fn refusal_text(r: &TransitionRefused) -> String {
    let head = format!("{} {} is", r.what, r.step_id);
    let phase = r.phase.name();
    match r.transition {
        Transition::Finish if r.phase == StepPhase::Collecting => {
            format!("{head} collecting: it ends by itself and cannot be finished early")
        }
        Transition::Finish => format!("{head} {phase}, not collecting"),
        Transition::Cancel => format!("{head} already {phase}"),
        Transition::Accept => match &r.phase {
            StepPhase::Failed(why) => format!("{head} {phase}: nothing to accept ({why})"),
            _ => format!("{head} {phase}: nothing to accept"),
        },
        Transition::Reject => format!("{head} {phase}: nothing to reject"),
    }
}

/// A step's identity, phase and result, with the transitions every step shares.
#[derive(Debug, Clone)]
pub struct Lifecycle<R> {
    what: String,
    step_id: String,
    phase: StepPhase,
    result: Option<R>,
}

impl<R> Lifecycle<R> {
    /// A step that starts collecting; `what` names it in refusals.
    pub fn new(what: impl Into<String>, step_id: String) -> Self {
        Self {
            what: what.into(),
            step_id,
            phase: StepPhase::Collecting,
            result: None,
        }
    }

    pub fn step_id(&self) -> &str {
        &self.step_id
    }

    pub fn phase(&self) -> &StepPhase {
        &self.phase
    }

    pub fn is_collecting(&self) -> bool {
        self.phase == StepPhase::Collecting
    }

    /// The computed result (pending, accepted, or rejected).
    pub fn result(&self) -> Option<&R> {
        self.result.as_ref()
    }

    fn refuse(&self, transition: Transition) -> TransitionRefused {
        TransitionRefused {
            what: self.what.clone(),
            step_id: self.step_id.clone(),
            phase: self.phase.clone(),
            transition,
        }
    }

    /// Collecting ended with a result to decide on.
    pub fn complete(&mut self, result: R) {
        self.result = Some(result);
        self.phase = StepPhase::Pending;
    }

    /// Collecting ended without a result.
    pub fn fail(&mut self, failure: StepFailure) {
        self.phase = StepPhase::Failed(failure);
    }

    /// Checks that the step may be finished early (it is collecting).
    pub fn check_finish(&self) -> Result<(), TransitionRefused> {
        if self.is_collecting() {
            Ok(())
        } else {
            Err(self.refuse(Transition::Finish))
        }
    }

    /// A refusal to finish early, for steps that end only by themselves.
    pub fn refuse_finish(&self) -> TransitionRefused {
        self.refuse(Transition::Finish)
    }

    /// Collecting or pending → cancelled.
    pub fn cancel(&mut self) -> Result<(), TransitionRefused> {
        if !self.phase.is_open() {
            return Err(self.refuse(Transition::Cancel));
        }
        self.phase = StepPhase::Cancelled;
        Ok(())
    }

    /// Pending → accepted: the result, for the caller to put in force.
    pub fn accept(&mut self) -> Result<&mut R, TransitionRefused> {
        if self.phase != StepPhase::Pending {
            return Err(self.refuse(Transition::Accept));
        }
        let refusal = self.refuse(Transition::Accept);
        let result = self.result.as_mut().ok_or(refusal)?;
        self.phase = StepPhase::Accepted;
        Ok(result)
    }

    /// Pending → rejected: the result is kept for the record, never put in force.
    pub fn reject(&mut self) -> Result<(), TransitionRefused> {
        if self.phase != StepPhase::Pending {
            return Err(self.refuse(Transition::Reject));
        }
        self.phase = StepPhase::Rejected;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use surgnav_core::session::FailureCause;

    use super::*;

    fn life() -> Lifecycle<u32> {
        Lifecycle::new("time-offset estimate", "offset-1".to_owned())
    }

    #[test]
    fn a_pending_result_is_accepted_once() {
        let mut l = life();
        l.complete(7);
        assert_eq!(*l.accept().unwrap(), 7);
        assert_eq!(*l.phase(), StepPhase::Accepted);
        let again = l.accept().unwrap_err();
        assert_eq!(again.transition, Transition::Accept);
        assert_eq!(
            again.to_string(),
            "time-offset estimate offset-1 is accepted: nothing to accept"
        );
    }

    #[test]
    fn nothing_is_accepted_or_rejected_while_collecting() {
        let mut l = life();
        assert!(l.accept().is_err());
        assert!(l.reject().is_err());
        assert!(l.is_collecting());
        l.check_finish().unwrap();
    }

    #[test]
    fn a_failed_step_says_why_it_has_nothing_to_accept() {
        let mut l = life();
        l.fail(StepFailure::new(FailureCause::Lost, "body not tracked"));
        assert_eq!(
            l.accept().unwrap_err().to_string(),
            "time-offset estimate offset-1 is failed: nothing to accept (body not tracked)"
        );
        assert!(l.cancel().is_err(), "a failed step is not open");
        assert!(l.check_finish().is_err());
    }

    #[test]
    fn a_pending_result_may_be_cancelled_or_rejected_but_not_both() {
        let mut l = life();
        l.complete(1);
        l.reject().unwrap();
        assert!(l.cancel().is_err());
        let mut l = life();
        l.complete(1);
        l.cancel().unwrap();
        assert_eq!(*l.phase(), StepPhase::Cancelled);
        assert!(l.reject().is_err());
    }
}
