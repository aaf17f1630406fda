//! What the localisation stages share beyond the stage loop, which `sgloc-runtime` keeps
//! (transport, loop, configuration, recording, stats): the run's site (robot, sheet, plant
//! numbering), the controller's clock and the join of its joint state to the frames, the
//! inspection record (`positions.jsonl`), the report's CSV records, and the sheet map.

pub mod controller;
pub mod controller_join;
pub mod positions;
pub mod report_records;
pub mod sheet_map;
pub mod site;
