fn main() -> std::process::ExitCode {
    sgloc_runtime::run_source_stage::<sgloc_robot_sim::RobotSim>()
}
