//! Which application a case was established with: a SHA-256 of every file the application was
//! read from (the application file, each mesh) and of the landmarks as loaded (they may come
//! from a landmark file the application names). A session file of a case keeps this digest; a
//! restart with a changed file refuses to restore the case and names what changed, so an edit
//! of `body_from_marker`, a mesh or a landmark never meets an old registration.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use sha2::{Digest, Sha256};
use surgnav_config::Application;

use crate::json_dir::FileError;

fn hex(bytes: &[u8]) -> String {
    bytes.iter().fold(String::with_capacity(64), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

fn file_digest(path: &std::path::Path) -> Result<String, FileError> {
    std::fs::read(path)
        .map(|bytes| hex(&Sha256::digest(&bytes)))
        .map_err(|source| FileError {
            path: path.to_owned(),
            source,
        })
}

/// The digest of `application`'s files and loaded landmarks, by name.
pub fn application_digest(
    application: &Application,
) -> Result<BTreeMap<String, String>, FileError> {
    let mut digest = BTreeMap::new();
    digest.insert(
        format!("application {}", application.source.display()),
        file_digest(&application.source)?,
    );
    for model in &application.models {
        digest.insert(
            format!("mesh {}", model.file.display()),
            file_digest(&model.file)?,
        );
    }
    let mut landmarks = Sha256::new();
    for l in &application.landmarks {
        let p = l.position_mm;
        landmarks.update(
            format!(
                "{}\t{:?}\t{:?}\t{:?}\t{}\n",
                l.name, p.x, p.y, p.z, l.register
            )
            .as_bytes(),
        );
    }
    digest.insert("landmarks".to_owned(), hex(&landmarks.finalize()));
    Ok(digest)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> Application {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/examples/ventricular_catheter.toml"
        );
        surgnav_config::load(std::path::Path::new(path)).unwrap()
    }

    #[test]
    fn the_digest_names_every_file_and_changes_with_a_landmark() {
        let app = example();
        let digest = application_digest(&app).unwrap();
        assert!(digest.keys().any(|k| k.starts_with("application ")));
        assert!(digest.contains_key("landmarks"));
        assert!(digest.values().all(|v| v.len() == 64));
        assert!(digest.keys().any(|k| k.starts_with("mesh ")), "{digest:?}");
        let mut moved = app.clone();
        moved.landmarks[0].position_mm.x += 0.5;
        let after = application_digest(&moved).unwrap();
        assert_ne!(digest["landmarks"], after["landmarks"]);
        assert_eq!(
            digest.iter().filter(|(k, v)| after[*k] != **v).count(),
            1,
            "only the landmarks changed"
        );
    }

    #[test]
    fn a_missing_file_is_an_error_naming_it() {
        let mut app = example();
        app.source = "/nonexistent/app.toml".into();
        let e = application_digest(&app).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/app.toml"), "{e}");
    }
}
