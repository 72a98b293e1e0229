// Large blocks on huge pages: src/alloc.rs says why.
#[global_allocator]
static ALLOC: stereoflow::kernels::alloc::HugePageAlloc = stereoflow::kernels::alloc::HugePageAlloc;

fn main() -> std::process::ExitCode {
    stereoflow::cli::main()
}
