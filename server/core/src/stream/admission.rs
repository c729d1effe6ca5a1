//! Which new connections a server takes before any of them has said who it is.
//!
//! A QUIC peer costs the server a handshake (the expensive half of TLS) and then buffers
//! until its Hello arrives; anyone who can send UDP to the port can be such a peer, from a
//! forged source address too. Admitted headsets are bounded elsewhere
//! ([`super::limits::StreamLimits::max_headsets`]); this budget bounds the others, so that a
//! flood of unknown peers never takes the places of the headsets that reconnect:
//! - at most `max_total` peers in their handshake or before their Hello, and `max_per_address`
//!   from one address;
//! - once `validate_above` are, a new peer must first prove it owns its address (a QUIC Retry:
//!   one round trip, no state on the server), which a forged source cannot.

use std::collections::HashMap;
use std::net::IpAddr;

/// The bounds on peers not yet admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PreHelloLimits {
    pub max_total: usize,
    pub max_per_address: usize,
    pub validate_above: usize,
}

impl Default for PreHelloLimits {
    fn default() -> Self {
        Self {
            // Eight headsets reconnecting at once after a Wi-Fi drop, twice over.
            max_total: 16,
            max_per_address: 4,
            validate_above: 4,
        }
    }
}

/// What to do with a new peer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Admission {
    /// Take it; it holds a place until it is admitted or gone ([`PreHelloBudget::release`]).
    Admit,
    /// Ask it to prove its address first.
    Validate,
    /// Refuse it, with why.
    Refuse(String),
}

/// The peers in their handshake or before their Hello, counted per address.
#[derive(Debug, Clone, Default)]
pub struct PreHelloBudget {
    limits: PreHelloLimits,
    total: usize,
    per_address: HashMap<IpAddr, usize>,
}

impl PreHelloBudget {
    pub fn new(limits: PreHelloLimits) -> Self {
        Self {
            limits,
            ..Self::default()
        }
    }

    /// Judges a new peer from `address`; `validated` when it already proved the address.
    pub fn admit(&mut self, address: IpAddr, validated: bool) -> Admission {
        if self.total >= self.limits.max_total {
            return Admission::Refuse(format!(
                "{} peers are in their handshake or before their Hello, the most the server takes",
                self.total
            ));
        }
        let from_address = self.per_address.get(&address).copied().unwrap_or(0);
        if from_address >= self.limits.max_per_address {
            return Admission::Refuse(format!(
                "{from_address} peers from {address} are in their handshake or before their Hello, the most one address may have"
            ));
        }
        if !validated && self.total >= self.limits.validate_above {
            return Admission::Validate;
        }
        self.total += 1;
        *self.per_address.entry(address).or_insert(0) += 1;
        Admission::Admit
    }

    /// A peer admitted earlier was admitted as a headset, refused, or is gone.
    pub fn release(&mut self, address: IpAddr) {
        if let Some(n) = self.per_address.get_mut(&address) {
            *n -= 1;
            if *n == 0 {
                self.per_address.remove(&address);
            }
            self.total = self.total.saturating_sub(1);
        }
    }

    /// Peers holding a place now.
    pub fn in_progress(&self) -> usize {
        self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ip(last: u8) -> IpAddr {
        IpAddr::from([10, 0, 0, last])
    }

    #[test]
    fn a_flood_from_one_address_leaves_places_for_the_others() {
        let mut budget = PreHelloBudget::new(PreHelloLimits {
            max_total: 6,
            max_per_address: 2,
            validate_above: 100,
        });
        assert_eq!(budget.admit(ip(1), false), Admission::Admit);
        assert_eq!(budget.admit(ip(1), false), Admission::Admit);
        assert!(
            matches!(budget.admit(ip(1), true), Admission::Refuse(why) if why.contains("from 10.0.0.1"))
        );
        assert_eq!(budget.admit(ip(2), false), Admission::Admit);
        budget.release(ip(1));
        assert_eq!(budget.admit(ip(1), false), Admission::Admit);
        assert_eq!(budget.in_progress(), 3);
    }

    #[test]
    fn under_load_new_peers_must_prove_their_address_and_the_total_is_capped() {
        let mut budget = PreHelloBudget::new(PreHelloLimits {
            max_total: 3,
            max_per_address: 3,
            validate_above: 1,
        });
        assert_eq!(budget.admit(ip(1), false), Admission::Admit);
        assert_eq!(budget.admit(ip(2), false), Admission::Validate);
        assert_eq!(budget.admit(ip(2), true), Admission::Admit);
        assert_eq!(budget.admit(ip(3), true), Admission::Admit);
        assert!(
            matches!(budget.admit(ip(4), true), Admission::Refuse(why) if why.contains("3 peers"))
        );
    }

    #[test]
    fn releasing_an_address_never_seen_changes_nothing() {
        let mut budget = PreHelloBudget::new(PreHelloLimits::default());
        budget.release(ip(9));
        assert_eq!(budget.in_progress(), 0);
        assert_eq!(budget.admit(ip(9), false), Admission::Admit);
    }
}
