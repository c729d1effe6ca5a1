#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! The OpenXR backend without a runtime: a clear error, not a crash. (With a runtime installed,
//! an instance must come up instead.)
#![cfg(feature = "openxr")]

use surgnav_render::xr::{XrError, create_instance};

/// Where the OpenXR loader looks for the active runtime (OpenXR loader specification, Linux).
fn runtime_configured() -> bool {
    if std::env::var_os("XR_RUNTIME_JSON").is_some() {
        return true;
    }
    let mut dirs: Vec<std::path::PathBuf> = Vec::new();
    if let Some(home) = std::env::var_os("XDG_CONFIG_HOME").or_else(|| {
        std::env::var_os("HOME").map(|h| std::path::Path::new(&h).join(".config").into_os_string())
    }) {
        dirs.push(home.into());
    }
    dirs.push("/etc/xdg".into());
    dirs.push("/etc".into());
    dirs.iter()
        .any(|d| d.join("openxr/1/active_runtime.json").exists())
}

#[test]
fn without_a_runtime_openxr_says_no_runtime_found() {
    let result = create_instance();
    if runtime_configured() {
        assert!(
            result.is_ok(),
            "a runtime is configured but: {:?}",
            result.err()
        );
        return;
    }
    let error = result
        .err()
        .expect("no runtime is configured, yet an instance was created");
    assert!(matches!(error, XrError::NoRuntime { .. }), "{error:?}");
    assert!(
        error.to_string().starts_with("no OpenXR runtime found"),
        "{error}"
    );
}
