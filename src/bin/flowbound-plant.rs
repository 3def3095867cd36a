//! The plant stage process of the flowbound stack: thin glue over
//! [`flowbound::stack::stages`].

#[global_allocator]
static ALLOC: flowbound::stack::alloc::CountingAlloc = flowbound::stack::alloc::CountingAlloc;

fn main() -> std::process::ExitCode {
    flowbound::stack::stages::main(flowbound::stack::stages::Stage::Plant)
}
