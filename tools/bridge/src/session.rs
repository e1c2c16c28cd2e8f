//! The Zenoh session of a `[bridge]` table.

use posebus_config::{Bridge, BridgeMode};
use zenoh::{Config, Session, Wait};

/// The Zenoh configuration of `bridge`: its mode, its listen and connect locators, and no
/// multicast scouting (peers are found only through the locators the deployment names, so
/// nothing leaves the host unless it says so).
///
/// # Errors
/// Zenoh's error if a value is refused.
pub fn config(bridge: &Bridge) -> zenoh::Result<Config> {
    config_of(bridge.mode, &bridge.listen, &bridge.connect)
}

/// The configuration [`config`] makes of a mode and its locators (also for a test's or a
/// benchmark's own Zenoh session, so it talks to a bridge with the bridge's settings).
///
/// # Errors
/// Zenoh's error if a value is refused.
pub fn config_of(mode: BridgeMode, listen: &[String], connect: &[String]) -> zenoh::Result<Config> {
    let json_list = |list: &[String]| serde_json::to_string(list).expect("strings serialize");
    let mut config = Config::default();
    config.insert_json5("mode", &serde_json::to_string(mode.as_str())?)?;
    config.insert_json5("listen/endpoints", &json_list(listen))?;
    config.insert_json5("connect/endpoints", &json_list(connect))?;
    config.insert_json5("scouting/multicast/enabled", "false")?;
    // Zenoh's defaults for the rest: a peer retries a `connect` locator that does not
    // answer yet, in the background (1 s, backing off to 4 s), and one whose link broke; a
    // client's session does not open while its router is unreachable (`posebus up`
    // restarts it).
    // A full transmit queue drops a pose at once instead of waiting for room (its
    // successor follows within a tick).
    config.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        "0",
    )?;
    Ok(config)
}

/// Opens the session of `bridge`.
///
/// # Errors
/// Zenoh's error (a locator that cannot be listened on, a refused configuration).
pub fn open(bridge: &Bridge) -> zenoh::Result<Session> {
    zenoh::open(config(bridge)?).wait()
}
