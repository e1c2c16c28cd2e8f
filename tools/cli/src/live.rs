//! What the commands that read a running deployment for a while share
//! (`register landmarks --live`, `calibrate imu --live`).

use std::path::Path;

use posebus_config::Deployment;

/// The deployment (`config`, or the embedded default) and the index of its tool `tool`,
/// for reading it live for `duration_s` seconds; `Err` says what is wrong with the request.
pub fn deployment_and_tool(
    config: Option<&Path>,
    tool: &str,
    duration_s: f64,
) -> Result<(Deployment, usize), String> {
    if !(duration_s.is_finite() && duration_s > 0.0) {
        return Err("--duration must be a positive number of seconds".into());
    }
    let deployment = Deployment::load_or_default(config).map_err(|e| e.to_string())?;
    let index = (deployment.tools.iter())
        .position(|t| t.name == tool)
        .ok_or_else(|| format!("the deployment has no tool {tool:?}"))?;
    Ok((deployment, index))
}
