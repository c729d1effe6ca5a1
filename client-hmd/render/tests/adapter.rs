#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Without a Vulkan driver, rendering fails with an error that names the package to install.

use std::process::Command;

use surgnav_render::HeadlessRenderer;

const CHILD: &str = "SURGNAV_RENDER_NO_DRIVER_CHILD";

#[test]
fn without_a_vulkan_driver_the_error_names_the_package() {
    if std::env::var_os(CHILD).is_some() {
        let error = HeadlessRenderer::new(8, 8).expect_err("no driver, yet an adapter");
        let message = error.to_string();
        assert!(message.contains("no GPU adapter found"), "{message}");
        assert!(message.contains("mesa-vulkan-drivers"), "{message}");
        return;
    }
    // Run this same test in a child whose Vulkan loader finds no driver manifest.
    let status = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "without_a_vulkan_driver_the_error_names_the_package",
            "--nocapture",
        ])
        .env(CHILD, "1")
        .env("VK_ICD_FILENAMES", "/nonexistent/surgnav-no-driver.json")
        .env("VK_DRIVER_FILES", "/nonexistent/surgnav-no-driver.json")
        .env("WGPU_BACKEND", "vulkan")
        .status()
        .unwrap();
    assert!(status.success(), "the child did not see the expected error");
}
