//! The inverse-kinematics stage process: the generic runner over [`flowbound_ik::IkStage`].

#[global_allocator]
static ALLOC: flowbound_runtime::alloc::CountingAlloc = flowbound_runtime::alloc::CountingAlloc;

fn main() -> std::process::ExitCode {
    flowbound_runtime::runner::stage_main::<flowbound_ik::IkStage>()
}
