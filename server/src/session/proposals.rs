//! Proposals: what a planning peer (3D Slicer over OpenIGTLink) sends for the session, a
//! POINT list (planned entry and target points, landmarks) or a registration computed
//! there, kept here for the operator to accept or reject. A proposal is never in force by
//! itself: it is a record until an operator decides, and the decision is audited in the
//! session's trail as the operator's. Accepting a proposed registration makes it the
//! session's pending registration (residuals at the landmarks captured here), which the
//! operator then puts in force, or rejects, as one computed here: the same checks, the same
//! audit. Accepting a point list keeps it as the operator's decision on record and hands it
//! to the session ([`SessionHub::accept_points`]), which sends it to every headset to draw in
//! image space.

use std::sync::{Mutex, PoisonError};

use nalgebra::{Isometry3, Point3};
use surgnav_core::session::{PlannedPoint, PlannedPointList};
use tracing::warn;

use super::SessionHub;
use super::state::SessionError;

/// Pending proposals kept before the oldest is dropped (a peer cannot grow memory).
pub const MAX_PENDING: usize = 64;

/// One point of a proposed list, as the peer sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct ProposedPoint {
    pub name: String,
    pub group: String,
    /// In the frame the peer names (`owner`; empty: its world, RAS for Slicer), mm.
    pub position_mm: [f64; 3],
    pub owner: String,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ProposalContent {
    Points(Vec<ProposedPoint>),
    /// A registration computed by the peer: image space (LPS, as everywhere in surgnav) to
    /// the patient reference.
    Registration {
        reference_from_image: Isometry3<f64>,
    },
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    Pending,
    Accepted {
        unix_ms: u64,
        /// A proposed registration: the pending registration it became.
        registration_id: Option<String>,
    },
    Rejected {
        unix_ms: u64,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Proposal {
    pub proposal_id: String,
    pub session_id: String,
    /// Who sent it (`openigtlink 127.0.0.1:50312`) and under which device name.
    pub source: String,
    pub device_name: String,
    pub received_unix_ms: u64,
    pub content: ProposalContent,
    pub decision: Decision,
}

impl Proposal {
    /// One line for the audit trail and the logs.
    pub fn summary(&self) -> String {
        match &self.content {
            ProposalContent::Points(points) => format!(
                "{} point(s) {:?} from {} ({})",
                points.len(),
                points.iter().map(|p| p.name.as_str()).collect::<Vec<_>>(),
                self.source,
                self.device_name
            ),
            ProposalContent::Registration {
                reference_from_image,
            } => format!(
                "registration (translation {:.1?} mm) from {} ({})",
                reference_from_image.translation.vector.as_slice(),
                self.source,
                self.device_name
            ),
        }
    }
}

/// An accepted point list as the headsets draw it: the points in the peer's world (no owner),
/// which for 3D Slicer is the image's RAS, converted to surgnav's image space (LPS: x and y
/// negated, as `ImageToReference` is published); and the names of the points left out (an
/// owner's frame surgnav does not know).
fn planned_list(proposal: &Proposal, points: &[ProposedPoint]) -> (PlannedPointList, Vec<String>) {
    let (drawn, skipped): (Vec<_>, Vec<_>) = points.iter().partition(|p| p.owner.is_empty());
    let list = PlannedPointList {
        proposal_id: proposal.proposal_id.clone(),
        proposed_by: format!("{} ({})", proposal.source, proposal.device_name),
        points: drawn
            .into_iter()
            .map(|p| {
                let [r, a, s] = p.position_mm;
                PlannedPoint {
                    name: p.name.clone(),
                    group: p.group.clone(),
                    position_image_mm: Point3::new(-r, -a, s),
                }
            })
            .collect(),
    };
    (list, skipped.into_iter().map(|p| p.name.clone()).collect())
}

/// A proposal that cannot be decided.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProposalError {
    #[error("no proposal {proposal_id:?} in session {session_id:?} (known: {known:?})")]
    Unknown {
        session_id: String,
        proposal_id: String,
        known: Vec<String>,
    },
    #[error("proposal {proposal_id:?} is already {decision}")]
    Decided {
        proposal_id: String,
        decision: &'static str,
    },
    #[error(transparent)]
    Session(#[from] SessionError),
}

/// The proposals of every session of a server; shared by the OpenIGTLink shell that
/// receives them and the control service the operator decides them through.
#[derive(Debug, Default)]
pub struct ProposalBook {
    inner: Mutex<Book>,
}

#[derive(Debug, Default)]
struct Book {
    next: u64,
    proposals: Vec<Proposal>,
}

impl ProposalBook {
    pub fn new() -> Self {
        Self::default()
    }

    /// Keeps a proposal and returns its id; past [`MAX_PENDING`] pending ones, the oldest
    /// pending one is dropped (and returned, to be logged).
    pub fn submit(
        &self,
        session_id: &str,
        source: String,
        device_name: String,
        received_unix_ms: u64,
        content: ProposalContent,
    ) -> (String, Option<Proposal>) {
        let mut book = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        book.next += 1;
        let proposal_id = format!("proposal-{}", book.next);
        book.proposals.push(Proposal {
            proposal_id: proposal_id.clone(),
            session_id: session_id.to_owned(),
            source,
            device_name,
            received_unix_ms,
            content,
            decision: Decision::Pending,
        });
        let pending = |p: &Proposal| p.decision == Decision::Pending;
        let dropped = if book.proposals.iter().filter(|p| pending(p)).count() > MAX_PENDING {
            book.proposals
                .iter()
                .position(pending)
                .map(|oldest| book.proposals.remove(oldest))
        } else {
            None
        };
        (proposal_id, dropped)
    }

    /// The session's proposals, oldest first.
    pub fn list(&self, session_id: &str) -> Vec<Proposal> {
        let book = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        book.proposals
            .iter()
            .filter(|p| p.session_id == session_id)
            .cloned()
            .collect()
    }

    /// Accepts (`accept`) or rejects a pending proposal, audited through `hub` as its actor.
    pub fn decide(
        &self,
        hub: &SessionHub,
        session_id: &str,
        proposal_id: &str,
        accept: bool,
        unix_ms: u64,
    ) -> Result<Proposal, ProposalError> {
        let mut book = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let known = || {
            book.proposals
                .iter()
                .filter(|p| p.session_id == session_id)
                .map(|p| p.proposal_id.clone())
                .collect()
        };
        let Some(index) = book
            .proposals
            .iter()
            .position(|p| p.session_id == session_id && p.proposal_id == proposal_id)
        else {
            return Err(ProposalError::Unknown {
                session_id: session_id.to_owned(),
                proposal_id: proposal_id.to_owned(),
                known: known(),
            });
        };
        let proposal = &book.proposals[index];
        match proposal.decision {
            Decision::Pending => {}
            Decision::Accepted { .. } => {
                return Err(ProposalError::Decided {
                    proposal_id: proposal_id.to_owned(),
                    decision: "accepted",
                });
            }
            Decision::Rejected { .. } => {
                return Err(ProposalError::Decided {
                    proposal_id: proposal_id.to_owned(),
                    decision: "rejected",
                });
            }
        }
        // A registration is adopted first: if the session refuses it (held, no reference, not
        // rigid), the proposal stays pending and nothing is audited as decided.
        let registration_id = match (&proposal.content, accept) {
            (
                ProposalContent::Registration {
                    reference_from_image,
                },
                true,
            ) => {
                let proposed_by = format!("{} ({})", proposal.source, proposal.device_name);
                let record =
                    hub.adopt_registration(session_id, reference_from_image, &proposed_by)?;
                Some(record.registration_id)
            }
            _ => None,
        };
        let verb = if accept { "accept" } else { "reject" };
        let outcome = registration_id
            .as_ref()
            .map(|id| format!(" (now pending as registration {id})"))
            .unwrap_or_default();
        hub.audit_decision(
            session_id,
            format!("{verb} {proposal_id}: {}{outcome}", proposal.summary()),
        )?;
        if let (ProposalContent::Points(points), true) = (&proposal.content, accept) {
            let (list, skipped) = planned_list(proposal, points);
            for name in skipped {
                warn!(proposal = proposal_id, point = %name, "accepted point not drawn on the headsets: it is in the frame of another owner than the peer's world (only points of its world, the image's RAS, are placed)");
            }
            hub.accept_points(session_id, list)?;
        }
        let proposal = &mut book.proposals[index];
        proposal.decision = if accept {
            Decision::Accepted {
                unix_ms,
                registration_id,
            }
        } else {
            Decision::Rejected { unix_ms }
        };
        Ok(proposal.clone())
    }
}
