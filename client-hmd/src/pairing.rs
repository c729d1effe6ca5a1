//! The pairing string the server prints (`surgnav://ADDRESS?sha256=HEX`):
//! where to connect and which certificate to pin. It holds no secret.

use std::fmt;
use std::net::SocketAddr;
use std::str::FromStr;

use crate::pin::Fingerprint;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pairing {
    pub server: SocketAddr,
    pub fingerprint: Fingerprint,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("pairing string {text:?}: {problem} (expected surgnav://HOST:PORT?sha256=<64 hex digits>)")]
pub struct BadPairing {
    pub text: String,
    pub problem: String,
}

impl FromStr for Pairing {
    type Err = BadPairing;

    fn from_str(text: &str) -> Result<Self, BadPairing> {
        let bad = |problem: &str| BadPairing {
            text: text.to_owned(),
            problem: problem.to_owned(),
        };
        let rest = text
            .trim()
            .strip_prefix("surgnav://")
            .ok_or_else(|| bad("must start with surgnav://"))?;
        let (address, query) = rest
            .split_once('?')
            .ok_or_else(|| bad("missing ?sha256=…"))?;
        let server = address
            .parse()
            .map_err(|_| bad("the address is not IP:PORT"))?;
        let fingerprint = query
            .split('&')
            .find_map(|pair| pair.strip_prefix("sha256="))
            .ok_or_else(|| bad("missing sha256="))?
            .parse()
            .map_err(|e: crate::pin::BadFingerprint| bad(&e.to_string()))?;
        Ok(Self {
            server,
            fingerprint,
        })
    }
}

impl fmt::Display for Pairing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "surgnav://{}?sha256={}", self.server, self.fingerprint)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairing_strings_round_trip_and_refusals_say_why() {
        let pairing = Pairing {
            server: "127.0.0.1:7200".parse().unwrap(),
            fingerprint: Fingerprint([0x5c; 32]),
        };
        assert_eq!(pairing.to_string().parse::<Pairing>(), Ok(pairing));
        let error = "surgnav://127.0.0.1:7200".parse::<Pairing>().unwrap_err();
        assert!(error.to_string().contains("missing ?sha256"), "{error}");
        let error = "http://x".parse::<Pairing>().unwrap_err();
        assert!(error.to_string().contains("surgnav://"), "{error}");
    }
}
