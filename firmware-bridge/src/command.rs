//! COMMAND_LONG from its seven parameters, as the bridge and the worlds behind it send it.

use mavlink::dialects::ardupilotmega as mav;

/// A COMMAND_LONG of `command` with `params` (param1..param7) to `(system, component)`;
/// `confirmation` counts retransmissions (0 the first time).
pub fn command_long(target: (u8, u8), command: mav::MavCmd, params: [f32; 7], confirmation: u8) -> mav::MavMessage {
    let [param1, param2, param3, param4, param5, param6, param7] = params;
    mav::MavMessage::COMMAND_LONG(mav::COMMAND_LONG_DATA {
        param1,
        param2,
        param3,
        param4,
        param5,
        param6,
        param7,
        command,
        target_system: target.0,
        target_component: target.1,
        confirmation,
    })
}
