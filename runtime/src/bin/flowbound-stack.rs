//! The one-process stack: a thread per stage, or one lockstep real-time thread (`--deployment threads|lockstep`).

#[global_allocator]
static ALLOC: flowbound_runtime::alloc::CountingAlloc = flowbound_runtime::alloc::CountingAlloc;

fn main() -> std::process::ExitCode {
    flowbound_runtime::deploy::stack_main()
}
