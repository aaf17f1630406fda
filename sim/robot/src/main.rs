fn main() -> std::process::ExitCode { sgloc_runtime::run_stage::<sgloc_robot_sim::RobotSim>() }
