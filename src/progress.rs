//! Progress bars that still report when nobody watches a terminal.

/// A progress bar over `n` items of a `stage`.
pub fn bar(n: usize, stage: &str, unit: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{stage} [{{bar:40}}] {{pos}}/{{len}} {unit} {{msg}} {{elapsed}} eta {{eta}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    log_unattended(&bar);
    bar
}

/// Points `bar` at a [`LogTerm`] when stderr is not a terminal (indicatif
/// would hide it): a long unattended collection or evaluation then logs
/// where it is.
pub fn log_unattended(bar: &indicatif::ProgressBar) {
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        bar.set_draw_target(indicatif::ProgressDrawTarget::term_like_with_hz(
            Box::new(LogTerm::default()),
            1,
        ));
    }
}

/// Where stderr is not a terminal (a `nohup` run, CI), indicatif hides its
/// bars; this draw target writes the bar as a `tracing` line instead, at
/// most once a minute, so an unattended run still shows its progress.
#[derive(Debug, Default)]
pub struct LogTerm {
    last: std::sync::Mutex<Option<std::time::Instant>>,
}

impl LogTerm {
    const EVERY: std::time::Duration = std::time::Duration::from_secs(60);

    /// Logs `s` unless it is blank or a line went out less than
    /// [`Self::EVERY`] ago; says whether it did.
    fn log(&self, s: &str) -> bool {
        let line = s.trim();
        if line.is_empty() {
            return false;
        }
        let Ok(mut last) = self.last.lock() else {
            return false;
        };
        let now = std::time::Instant::now();
        if last.is_some_and(|t| now.duration_since(t) < Self::EVERY) {
            return false;
        }
        *last = Some(now);
        tracing::info!("{line}");
        true
    }
}

impl indicatif::TermLike for LogTerm {
    fn width(&self) -> u16 {
        120
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.log(s);
        Ok(())
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        self.log(s);
        Ok(())
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logs_at_most_once_a_minute_and_skips_blank_lines() {
        let t = LogTerm::default();
        assert!(!t.log("   "));
        assert!(t.log("collect [====] 3/60 episodes"));
        assert!(!t.log("collect [====] 4/60 episodes"));
        if let Ok(mut last) = t.last.lock() {
            *last = Some(std::time::Instant::now() - LogTerm::EVERY);
        }
        assert!(t.log("collect [=====] 5/60 episodes"));
    }
}
