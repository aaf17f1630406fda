fn main() -> std::process::ExitCode {
    sgloc_runtime::run_filter_stage::<sgloc_score::ScoreStage>()
}
