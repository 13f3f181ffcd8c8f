//! External tools: finding them, and skipping (or, with `RATEBENCH_REQUIRE_TOOLS=1`, failing)
//! a test when one is missing.

use std::path::PathBuf;

/// Whether a missing prerequisite is a failure (`RATEBENCH_REQUIRE_TOOLS=1`) rather than a skip.
pub fn tools_required() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

/// Prints a skip notice, or panics when `RATEBENCH_REQUIRE_TOOLS=1`.
pub fn skip_or_fail(test: &str, why: &str) {
    if tools_required() {
        panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
    }
    println!("SKIPPED: {test}: {why}");
}

/// Finds an executable on the `PATH`; `None` (after [`skip_or_fail`] with `install`) when it
/// is missing.
pub fn find_tool(test: &str, name: &str, install: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|dir| dir.join(name))
            .find(|candidate| candidate.is_file())
    });
    if found.is_none() {
        skip_or_fail(test, &format!("{name} not installed ({install})"));
    }
    found
}

/// python3 that can import `modules` (a comma-separated list, as in `import a, b`); `None`
/// (after [`skip_or_fail`], naming `install`) when python3 or a module is missing.
pub fn python_with(test: &str, modules: &str, install: &str) -> Option<PathBuf> {
    let python = find_tool(test, "python3", "apt-get install python3")?;
    let ok = std::process::Command::new(&python)
        .args(["-c", &format!("import {modules}")])
        .stderr(std::process::Stdio::null())
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        skip_or_fail(
            test,
            &format!("python3 cannot import {modules} ({install})"),
        );
        return None;
    }
    Some(python)
}
