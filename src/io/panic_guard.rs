//! Third-party code that panics where it should return an error: zune-jpeg's IDCT and
//! MCU code on hostile input (found by fuzzing), candle's pickle reader, and cudarc when a
//! CUDA library is missing. Each call runs under `catch_unwind` with the panic message
//! kept off stderr, and a panic becomes an ordinary error. Aborts (stack overflow,
//! allocation failure) cannot be caught: the readers' size checks and the pickle scan
//! prevent those before the decoder runs.

use std::cell::Cell;
use std::sync::Once;

thread_local! {
    static GUARDED: Cell<bool> = const { Cell::new(false) };
}

static HOOK: Once = Once::new();

/// Runs `f`; a panic inside it returns None (and prints nothing).
pub fn catch<T>(f: impl FnOnce() -> T) -> Option<T> {
    catch_message(f).ok()
}

/// Runs `f`; a panic inside it returns its message (and prints nothing).
pub fn catch_message<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !GUARDED.with(Cell::get) {
                default(info);
            }
        }));
    });
    let was = GUARDED.with(|g| g.replace(true));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(was));
    result.map_err(|payload| {
        if let Some(s) = payload.downcast_ref::<&str>() {
            s.to_string()
        } else if let Some(s) = payload.downcast_ref::<String>() {
            s.clone()
        } else {
            "a library panicked without a message".to_string()
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_becomes_its_message_and_a_value_passes_through() {
        assert_eq!(catch_message(|| 7), Ok(7));
        assert_eq!(
            catch_message(|| -> i32 { panic!("lost {}", 3) }),
            Err("lost 3".to_string())
        );
        assert_eq!(catch(|| -> i32 { panic!("quiet") }), None);
    }
}
