fn main() -> std::process::ExitCode {
    sgloc_runtime::run_stage::<sgloc_sim_camera::SimCamera>()
}
