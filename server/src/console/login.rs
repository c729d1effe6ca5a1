//! Who is logged in at the console, and whether a request may change state: the pure half of
//! the console's security, tested without a socket.
//!
//! An operator logs in with their name and the operator token (the one the gRPC service takes,
//! compared in constant time). The server answers with a random login id in a cookie the page's
//! scripts cannot read (`HttpOnly`), that travels only over HTTPS (`Secure`) and never with a
//! request another site starts (`SameSite=Strict`), under the `__Host-` prefix so no other host
//! or path can set it. Every state change also carries the login's CSRF token in a header, and
//! a request whose `Origin` or `Sec-Fetch-Site` says it came from another site is refused
//! before its login is looked at. Time comes in as `now_ns` (Unix time, so a login kept across
//! a restart keeps its age).
//!
//! Logins are kept by the SHA-256 of their id, never by the id itself: what the console keeps
//! in memory and what [`Logins::record`] gives to be written to disk (so that a restarted server
//! knows its operators' logins, [`Logins::restore`]) log no one in without the cookie. The CSRF
//! token is kept as it is: it is worth nothing without the login's cookie, and the page that
//! holds it must keep working after a restart.

use std::collections::HashMap;
use std::sync::{Mutex, PoisonError};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

/// The cookie's name: `__Host-` makes the browser refuse it unless it is `Secure`, has
/// `Path=/` and no `Domain`.
pub const COOKIE_NAME: &str = "__Host-surgnav-console";

/// The header a state change carries its login's CSRF token in.
pub const CSRF_HEADER: &str = "x-csrf-token";

/// Random bytes in a login id and in a CSRF token (hex-encoded to twice as many characters).
const SECRET_BYTES: usize = 32;

/// Longest operator name, characters.
pub const MAX_NAME_CHARS: usize = 64;

/// A login's last use is worth writing down again once it is this much newer than the use last
/// marked for saving: a restart may end a login up to this much before its idle timeout, and a
/// page making requests all day writes its login at most once a minute.
pub const LAST_USE_SAVED_EVERY_NS: i64 = 60 * 1_000_000_000;

/// How the console keeps logins.
#[derive(Debug, Clone, Copy)]
pub struct LoginPolicy {
    /// A login unused for this long is gone (the operator logs in again).
    pub idle_timeout_ns: i64,
    /// Logins kept at once; the least recently used goes first.
    pub max_logins: usize,
}

impl Default for LoginPolicy {
    fn default() -> Self {
        Self {
            // A case is hours long; an unattended console is logged out after one hour.
            idle_timeout_ns: 3_600 * 1_000_000_000,
            max_logins: 32,
        }
    }
}

/// One operator's login.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Login {
    /// The name they gave; every change they make is audited under it.
    pub operator: String,
    /// What their state changes carry in [`CSRF_HEADER`].
    pub csrf: String,
    last_used_ns: i64,
    /// The last use marked for saving (see [`LAST_USE_SAVED_EVERY_NS`]).
    marked_used_ns: i64,
}

/// One login as written to disk: the SHA-256 of its id (never the id: the file alone logs no
/// one in), its operator, its CSRF token and its last use (Unix ns).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredLogin {
    pub id_sha256: String,
    pub operator: String,
    pub csrf: String,
    pub last_used_unix_ns: i64,
}

/// Every login of a console, as written to disk.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoginsRecord {
    pub logins: Vec<StoredLogin>,
}

/// Why a record of logins was not restored; the console then starts with none.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RestoreError {
    #[error("login {index}: {field}: {reason}")]
    Entry {
        index: usize,
        field: &'static str,
        reason: String,
    },
}

/// Why a login was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LoginError {
    #[error("wrong operator token")]
    WrongToken,
    #[error("operator name: {reason}")]
    BadName { reason: String },
    #[error("the OS random source failed: {0}")]
    Random(String),
}

/// Why a request was refused before it reached the session.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("not logged in (or the login expired): log in with your name and the operator token")]
    NotLoggedIn,
    #[error("cross-site request refused: Origin {origin:?} is not this console ({expected:?})")]
    CrossOrigin { origin: String, expected: String },
    #[error("cross-site request refused: Sec-Fetch-Site is {site:?}")]
    CrossSite { site: String },
    #[error("missing CSRF token: send the login's token in the {CSRF_HEADER} header")]
    MissingCsrf,
    #[error("wrong CSRF token")]
    WrongCsrf,
}

/// What a request says about where it came from and who sent it.
#[derive(Debug, Clone, Copy, Default)]
pub struct RequestFacts<'a> {
    /// The host the request was addressed to (`Host`, or HTTP/2's `:authority`).
    pub host: Option<&'a str>,
    pub origin: Option<&'a str>,
    pub sec_fetch_site: Option<&'a str>,
    /// The login id from the cookie.
    pub login_id: Option<&'a str>,
    pub csrf: Option<&'a str>,
}

/// Refuses a request another site started: an `Origin` that is not `https://<host>`, or a
/// `Sec-Fetch-Site` other than `same-origin` (`none`, a page the operator typed or
/// bookmarked, only for what changes nothing).
pub fn same_origin(facts: &RequestFacts<'_>, changes_state: bool) -> Result<(), Refusal> {
    if let Some(origin) = facts.origin {
        let expected = format!("https://{}", facts.host.unwrap_or_default());
        if facts.host.is_none() || !origin.eq_ignore_ascii_case(&expected) {
            return Err(Refusal::CrossOrigin {
                origin: origin.to_owned(),
                expected,
            });
        }
    }
    match facts.sec_fetch_site {
        None | Some("same-origin") => Ok(()),
        Some("none") if !changes_state => Ok(()),
        Some(site) => Err(Refusal::CrossSite {
            site: site.to_owned(),
        }),
    }
}

/// The console's logins, by the SHA-256 of their ids.
#[derive(Debug)]
pub struct Logins {
    policy: LoginPolicy,
    kept: Mutex<Kept>,
}

#[derive(Debug, Default)]
struct Kept {
    by_id_sha256: HashMap<String, Login>,
    /// Bumped by every change a saved record should follow: a login in or out, expired or
    /// evicted, or used [`LAST_USE_SAVED_EVERY_NS`] after the use last marked.
    generation: u64,
}

/// The SHA-256 of a login id, hex: what the console keeps instead of the id.
pub fn login_id_sha256(login_id: &str) -> String {
    hex(&Sha256::digest(login_id.as_bytes()))
}

impl Logins {
    pub fn new(policy: LoginPolicy) -> Self {
        Self {
            policy,
            kept: Mutex::new(Kept::default()),
        }
    }

    /// The logins of `record` that have not expired by `now_ns`, the most recently used
    /// [`LoginPolicy::max_logins`] of them. Every entry is checked as a login made here would
    /// be (a SHA-256 and a token of the right form, a valid operator name); one that is not
    /// refuses the whole record.
    pub fn restore(
        policy: LoginPolicy,
        record: LoginsRecord,
        now_ns: i64,
    ) -> Result<Self, RestoreError> {
        let mut by_id_sha256 = HashMap::new();
        let mut entries = record.logins;
        for (index, stored) in entries.iter().enumerate() {
            let bad = |field: &'static str, reason: &str| RestoreError::Entry {
                index,
                field,
                reason: reason.to_owned(),
            };
            if !is_hex(&stored.id_sha256, 2 * 32) {
                return Err(bad("id_sha256", "not a SHA-256 in hex"));
            }
            if !is_hex(&stored.csrf, 2 * SECRET_BYTES) {
                return Err(bad("csrf", "not a token this console makes"));
            }
            match operator_name(&stored.operator) {
                Ok(name) if name == stored.operator => {}
                Ok(_) => return Err(bad("operator", "not trimmed")),
                Err(e) => return Err(bad("operator", &e.to_string())),
            }
        }
        // Newest first; a last use in the future (a clock set back) counts as now.
        entries.sort_by_key(|l| std::cmp::Reverse(l.last_used_unix_ns));
        for stored in entries {
            let last_used_ns = stored.last_used_unix_ns.min(now_ns);
            if now_ns.saturating_sub(last_used_ns) >= policy.idle_timeout_ns
                || by_id_sha256.len() >= policy.max_logins.max(1)
            {
                continue;
            }
            by_id_sha256.entry(stored.id_sha256).or_insert(Login {
                operator: stored.operator,
                csrf: stored.csrf,
                last_used_ns,
                marked_used_ns: last_used_ns,
            });
        }
        Ok(Self {
            policy,
            kept: Mutex::new(Kept {
                by_id_sha256,
                generation: 0,
            }),
        })
    }

    /// Every login as it is to be written down, with the generation it is of (compare with
    /// [`Logins::generation`] to know whether a newer one is due).
    pub fn record(&self) -> (u64, LoginsRecord) {
        let kept = self.kept.lock().unwrap_or_else(PoisonError::into_inner);
        let mut logins: Vec<StoredLogin> = kept
            .by_id_sha256
            .iter()
            .map(|(id_sha256, l)| StoredLogin {
                id_sha256: id_sha256.clone(),
                operator: l.operator.clone(),
                csrf: l.csrf.clone(),
                last_used_unix_ns: l.marked_used_ns,
            })
            .collect();
        logins.sort_by(|a, b| a.id_sha256.cmp(&b.id_sha256));
        (kept.generation, LoginsRecord { logins })
    }

    /// Bumped by every change the written record should follow.
    pub fn generation(&self) -> u64 {
        self.kept
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .generation
    }

    /// How many logins are kept.
    pub fn len(&self) -> usize {
        self.kept
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .by_id_sha256
            .len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Logs `name` in if `token_matches`: the new login's id (the cookie's value) and login.
    pub fn log_in(
        &self,
        name: &str,
        token_matches: bool,
        now_ns: i64,
    ) -> Result<(String, Login), LoginError> {
        let operator = operator_name(name)?;
        if !token_matches {
            return Err(LoginError::WrongToken);
        }
        let login = Login {
            operator,
            csrf: random_hex()?,
            last_used_ns: now_ns,
            marked_used_ns: now_ns,
        };
        let id = random_hex()?;
        let mut kept = self.kept.lock().unwrap_or_else(PoisonError::into_inner);
        self.expire(&mut kept, now_ns);
        let logins = &mut kept.by_id_sha256;
        while logins.len() >= self.policy.max_logins.max(1) {
            let oldest = logins
                .iter()
                .min_by_key(|(_, l)| l.last_used_ns)
                .map(|(id, _)| id.clone());
            match oldest {
                Some(oldest) => logins.remove(&oldest),
                None => break,
            };
        }
        logins.insert(login_id_sha256(&id), login.clone());
        kept.generation += 1;
        Ok((id, login))
    }

    /// Ends a login (log out); unknown ids are ignored.
    pub fn log_out(&self, login_id: &str) {
        let mut kept = self.kept.lock().unwrap_or_else(PoisonError::into_inner);
        if kept
            .by_id_sha256
            .remove(&login_id_sha256(login_id))
            .is_some()
        {
            kept.generation += 1;
        }
    }

    /// The login a request belongs to, checked for a state change (same origin, the login's
    /// CSRF token) or for a read (same origin). Using a login keeps it alive.
    pub fn check(
        &self,
        facts: &RequestFacts<'_>,
        changes_state: bool,
        now_ns: i64,
    ) -> Result<Login, Refusal> {
        same_origin(facts, changes_state)?;
        let mut kept = self.kept.lock().unwrap_or_else(PoisonError::into_inner);
        self.expire(&mut kept, now_ns);
        let login = facts
            .login_id
            .and_then(|id| kept.by_id_sha256.get_mut(&login_id_sha256(id)))
            .ok_or(Refusal::NotLoggedIn)?;
        if changes_state {
            let presented = facts.csrf.ok_or(Refusal::MissingCsrf)?;
            if !bool::from(presented.as_bytes().ct_eq(login.csrf.as_bytes())) {
                return Err(Refusal::WrongCsrf);
            }
        }
        login.last_used_ns = now_ns;
        let marked = now_ns.saturating_sub(login.marked_used_ns) >= LAST_USE_SAVED_EVERY_NS;
        if marked {
            login.marked_used_ns = now_ns;
        }
        let login = login.clone();
        if marked {
            kept.generation += 1;
        }
        Ok(login)
    }

    fn expire(&self, kept: &mut Kept, now_ns: i64) {
        let timeout = self.policy.idle_timeout_ns;
        let before = kept.by_id_sha256.len();
        kept.by_id_sha256
            .retain(|_, l| now_ns.saturating_sub(l.last_used_ns) < timeout);
        if kept.by_id_sha256.len() != before {
            kept.generation += 1;
        }
    }
}

/// The `Set-Cookie` value for a login id (`None`: the cookie that ends it).
pub fn cookie(login_id: Option<&str>) -> String {
    match login_id {
        Some(id) => format!("{COOKIE_NAME}={id}; Path=/; Secure; HttpOnly; SameSite=Strict"),
        None => format!("{COOKIE_NAME}=; Path=/; Secure; HttpOnly; SameSite=Strict; Max-Age=0"),
    }
}

/// The login id in a `Cookie` header, if there is one.
pub fn login_id_from_cookies(header: &str) -> Option<&str> {
    header
        .split(';')
        .filter_map(|pair| pair.trim().split_once('='))
        .find(|(name, _)| *name == COOKIE_NAME)
        .map(|(_, value)| value)
        .filter(|value| !value.is_empty())
}

/// A name as the audit trail will show it: trimmed, 1 to [`MAX_NAME_CHARS`] characters, no
/// control characters.
fn operator_name(name: &str) -> Result<String, LoginError> {
    let name = name.trim();
    let bad = |reason: &str| LoginError::BadName {
        reason: reason.to_owned(),
    };
    if name.is_empty() {
        return Err(bad("missing (the audit trail names who made each change)"));
    }
    if name.chars().count() > MAX_NAME_CHARS {
        return Err(bad(&format!("longer than {MAX_NAME_CHARS} characters")));
    }
    if name.chars().any(char::is_control) {
        return Err(bad("has control characters"));
    }
    Ok(name.to_owned())
}

fn random_hex() -> Result<String, LoginError> {
    let mut bytes = [0u8; SECRET_BYTES];
    getrandom::fill(&mut bytes).map_err(|e| LoginError::Random(e.to_string()))?;
    Ok(hex(&bytes))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Lower-case hex of exactly `chars` characters, as [`hex`] writes it.
fn is_hex(text: &str, chars: usize) -> bool {
    text.len() == chars && text.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    const SECOND_NS: i64 = 1_000_000_000;

    /// A same-origin request from the console's own page with login `id`.
    pub(in crate::console) fn facts<'a>(id: &'a str, csrf: Option<&'a str>) -> RequestFacts<'a> {
        RequestFacts {
            host: Some("127.0.0.1:7300"),
            origin: Some("https://127.0.0.1:7300"),
            sec_fetch_site: Some("same-origin"),
            login_id: Some(id),
            csrf,
        }
    }

    #[test]
    fn a_wrong_token_or_a_bad_name_logs_no_one_in() {
        let logins = Logins::new(LoginPolicy::default());
        assert_eq!(
            logins.log_in("alice", false, 0).unwrap_err(),
            LoginError::WrongToken
        );
        assert!(matches!(
            logins.log_in("  ", true, 0).unwrap_err(),
            LoginError::BadName { .. }
        ));
        assert!(matches!(
            logins.log_in("a\u{7}b", true, 0).unwrap_err(),
            LoginError::BadName { .. }
        ));
        assert!(matches!(
            logins
                .log_in(&"x".repeat(MAX_NAME_CHARS + 1), true, 0)
                .unwrap_err(),
            LoginError::BadName { .. }
        ));
    }

    #[test]
    fn a_state_change_needs_the_logins_own_csrf_token() {
        let logins = Logins::new(LoginPolicy::default());
        let (id, login) = logins.log_in(" alice ", true, 0).unwrap();
        assert_eq!(login.operator, "alice");
        assert_eq!(
            logins.check(&facts(&id, None), true, 1).unwrap_err(),
            Refusal::MissingCsrf
        );
        let (_, other) = logins.log_in("bob", true, 0).unwrap();
        assert_eq!(
            logins
                .check(&facts(&id, Some(&other.csrf)), true, 1)
                .unwrap_err(),
            Refusal::WrongCsrf
        );
        assert_eq!(
            logins
                .check(&facts(&id, Some(&login.csrf)), true, 1)
                .unwrap()
                .operator,
            "alice"
        );
        // A read needs the login, not the token.
        logins.check(&facts(&id, None), false, 1).unwrap();
    }

    #[test]
    fn requests_from_another_site_are_refused_before_the_login_is_used() {
        let logins = Logins::new(LoginPolicy::default());
        let (id, login) = logins.log_in("alice", true, 0).unwrap();
        let mut foreign = facts(&id, Some(&login.csrf));
        foreign.origin = Some("https://evil.example");
        assert!(matches!(
            logins.check(&foreign, true, 1).unwrap_err(),
            Refusal::CrossOrigin { .. }
        ));
        let mut plain_http = facts(&id, Some(&login.csrf));
        plain_http.origin = Some("http://127.0.0.1:7300");
        assert!(matches!(
            logins.check(&plain_http, true, 1).unwrap_err(),
            Refusal::CrossOrigin { .. }
        ));
        let mut cross_site = facts(&id, Some(&login.csrf));
        cross_site.origin = None;
        cross_site.sec_fetch_site = Some("cross-site");
        assert!(matches!(
            logins.check(&cross_site, false, 1).unwrap_err(),
            Refusal::CrossSite { .. }
        ));
        // Typed into the address bar: a read, never a change.
        let mut typed = facts(&id, Some(&login.csrf));
        typed.origin = None;
        typed.sec_fetch_site = Some("none");
        logins.check(&typed, false, 1).unwrap();
        assert!(logins.check(&typed, true, 1).is_err());
    }

    #[test]
    fn an_idle_login_expires_and_a_used_one_lives_on() {
        let policy = LoginPolicy {
            idle_timeout_ns: 10 * SECOND_NS,
            max_logins: 4,
        };
        let logins = Logins::new(policy);
        let (id, _) = logins.log_in("alice", true, 0).unwrap();
        logins
            .check(&facts(&id, None), false, 9 * SECOND_NS)
            .unwrap();
        logins
            .check(&facts(&id, None), false, 18 * SECOND_NS)
            .unwrap();
        assert_eq!(
            logins
                .check(&facts(&id, None), false, 28 * SECOND_NS)
                .unwrap_err(),
            Refusal::NotLoggedIn
        );
    }

    #[test]
    fn the_oldest_login_goes_when_too_many_are_kept_and_log_out_ends_one() {
        let policy = LoginPolicy {
            idle_timeout_ns: 100 * SECOND_NS,
            max_logins: 2,
        };
        let logins = Logins::new(policy);
        let (first, _) = logins.log_in("a", true, 0).unwrap();
        let (second, _) = logins.log_in("b", true, 1).unwrap();
        let (third, _) = logins.log_in("c", true, 2).unwrap();
        assert!(logins.check(&facts(&first, None), false, 3).is_err());
        logins.check(&facts(&second, None), false, 3).unwrap();
        logins.log_out(&third);
        assert!(logins.check(&facts(&third, None), false, 3).is_err());
    }

    #[test]
    fn a_restored_record_keeps_a_live_login_with_its_token_and_drops_an_expired_one() {
        let policy = LoginPolicy {
            idle_timeout_ns: 100 * SECOND_NS,
            max_logins: 4,
        };
        let logins = Logins::new(policy);
        let (alice, alice_login) = logins.log_in("alice", true, 0).unwrap();
        let (bob, _) = logins.log_in("bob", true, 0).unwrap();
        let before = logins.generation();
        // A use within a minute of the last one marked is not worth a write; a later one is.
        logins
            .check(&facts(&alice, None), false, 30 * SECOND_NS)
            .unwrap();
        assert_eq!(logins.generation(), before);
        logins
            .check(&facts(&alice, None), false, 70 * SECOND_NS)
            .unwrap();
        assert!(logins.generation() > before);
        let (_, record) = logins.record();

        let restored = Logins::restore(policy, record, 120 * SECOND_NS).unwrap();
        assert_eq!(restored.len(), 1, "bob, unused for 120 s, expired");
        let again = restored
            .check(
                &facts(&alice, Some(&alice_login.csrf)),
                true,
                121 * SECOND_NS,
            )
            .unwrap();
        assert_eq!(again.operator, "alice");
        assert_eq!(
            again.csrf, alice_login.csrf,
            "the page's CSRF token still holds"
        );
        assert_eq!(
            restored
                .check(&facts(&bob, None), false, 121 * SECOND_NS)
                .unwrap_err(),
            Refusal::NotLoggedIn
        );
        assert_eq!(
            restored
                .check(&facts(&alice, Some(&"0".repeat(64))), true, 122 * SECOND_NS)
                .unwrap_err(),
            Refusal::WrongCsrf
        );
    }

    #[test]
    fn the_record_holds_the_ids_hash_never_the_id() {
        let logins = Logins::new(LoginPolicy::default());
        let (id, _) = logins.log_in("alice", true, 0).unwrap();
        let (_, record) = logins.record();
        let text = serde_json::to_string(&record).unwrap();
        assert!(!text.contains(&id), "{text}");
        assert_eq!(record.logins[0].id_sha256, login_id_sha256(&id));
        // A file's hash presented as a cookie logs no one in.
        let restored = Logins::restore(LoginPolicy::default(), record.clone(), 1).unwrap();
        assert_eq!(
            restored
                .check(&facts(&record.logins[0].id_sha256, None), false, 2)
                .unwrap_err(),
            Refusal::NotLoggedIn
        );
        restored.check(&facts(&id, None), false, 2).unwrap();
    }

    #[test]
    fn restore_keeps_the_newest_within_the_bound_and_refuses_a_malformed_entry() {
        let policy = LoginPolicy {
            idle_timeout_ns: 100 * SECOND_NS,
            max_logins: 2,
        };
        let stored = |n: u8, last_used_unix_ns| StoredLogin {
            id_sha256: login_id_sha256(&n.to_string()),
            operator: format!("op{n}"),
            csrf: "ab".repeat(32),
            last_used_unix_ns,
        };
        let record = LoginsRecord {
            logins: vec![stored(1, 10), stored(2, 30), stored(3, 20)],
        };
        let restored = Logins::restore(policy, record.clone(), 40).unwrap();
        let (_, kept) = restored.record();
        let mut names: Vec<_> = kept.logins.iter().map(|l| l.operator.clone()).collect();
        names.sort();
        assert_eq!(names, ["op2", "op3"]);
        for (field, change) in [
            (
                "id_sha256",
                (|l: &mut StoredLogin| l.id_sha256.push('0')) as fn(&mut StoredLogin),
            ),
            ("csrf", |l| l.csrf = "XYZ".to_owned()),
            ("operator", |l| l.operator = " op1".to_owned()),
            ("operator", |l| l.operator = "a\u{7}".to_owned()),
        ] {
            let mut bad = record.clone();
            change(&mut bad.logins[1]);
            match Logins::restore(policy, bad, 40) {
                Err(RestoreError::Entry {
                    index: 1, field: f, ..
                }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
    }

    #[test]
    fn the_cookie_is_host_only_secure_http_only_and_strict() {
        let set = cookie(Some("abc"));
        for flag in ["Path=/", "Secure", "HttpOnly", "SameSite=Strict"] {
            assert!(set.split("; ").any(|f| f == flag), "{set} lacks {flag}");
        }
        assert!(set.starts_with("__Host-surgnav-console=abc;"));
        assert!(!set.contains("Domain"));
        assert!(cookie(None).contains("Max-Age=0"));
        assert_eq!(
            login_id_from_cookies("x=1; __Host-surgnav-console=abc; y=2"),
            Some("abc")
        );
        assert_eq!(login_id_from_cookies("__Host-surgnav-console="), None);
        assert_eq!(login_id_from_cookies("other=abc"), None);
    }
}
