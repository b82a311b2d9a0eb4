//! `althold top`: the running graph on one screen (ratatui), refreshed about twice a second;
//! `--once [--json]` prints one snapshot for scripts.

use crate::cli::*;
use althold::ctl::LinkDirectionView;
use althold::top::{DroneRow, ProcessRow, Snapshot, Top};
use anyhow::{Context, Result, bail};
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout};
use ratatui::style::{Modifier, Style, Stylize};
use ratatui::text::Line;
use ratatui::widgets::{Block, Paragraph, Row, Table};
use std::time::{Duration, Instant};

/// How often the heartbeats are drained between refreshes: a graph of many drones beats faster
/// than a heartbeat subscriber's buffer (64) holds for long.
const DRAIN_PERIOD: Duration = Duration::from_millis(20);

pub fn run(a: TopArgs) -> Result<i32> {
    let mut top = Top::connect(&a.target.name, a.target.drone_id)?;
    if a.refresh_ms < 100 {
        bail!("--refresh-ms must be at least 100");
    }
    if a.once {
        // Two looks half a second apart: the rates and CPU shares are differences.
        let ids: Vec<u32> = top.drone_ids().collect();
        top.snapshot(&[], Duration::from_millis(300))?;
        let snap = top.snapshot(&ids, Duration::from_millis(500))?;
        if a.json {
            println!("{}", serde_json::to_string(&snap)?);
        } else {
            print!("{}", render_text(&snap));
        }
        return Ok(0);
    }
    if !std::io::IsTerminal::is_terminal(&std::io::stdout()) {
        bail!("althold top needs a terminal (use --once or --once --json in scripts)");
    }
    let ids: Vec<u32> = top.drone_ids().collect();
    let mut selected = ids
        .iter()
        .position(|&i| i == a.target.drone_id)
        .unwrap_or(0);
    let refresh = Duration::from_millis(a.refresh_ms);
    // SIGTERM, SIGHUP (its terminal closed) and SIGINT from outside end it like `q`: its node
    // is dropped and, if it was the graph's last process, nothing of the graph stays.
    althold_runtime::runtime::catch_termination_early();
    althold_runtime::runtime::catch_hangup();
    watch_the_terminal();
    let mut terminal = ratatui::init();
    let result = (|| -> Result<()> {
        // The first screen waits for a round of heartbeats (every process beats at 5 Hz).
        let mut snap = top.snapshot(&[ids[selected]], Duration::from_millis(250))?;
        let mut last = Instant::now();
        loop {
            if althold_runtime::runtime::stop_requested()
                || TERMINAL_GONE.load(std::sync::atomic::Ordering::Relaxed)
            {
                return Ok(());
            }
            match terminal.draw(|f| draw(f, &snap, selected, ids.len())) {
                Ok(_) => {}
                // The terminal went away between two looks (EIO): as if it was seen gone.
                Err(e) if e.raw_os_error() == Some(rustix::io::Errno::IO.raw_os_error()) => {
                    detach_from_terminal();
                    return Ok(());
                }
                Err(e) => return Err(e).context("cannot draw"),
            }
            if event::poll(DRAIN_PERIOD)?
                && let Event::Key(k) = event::read()?
                && k.kind == KeyEventKind::Press
            {
                let before = selected;
                match k.code {
                    KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                    KeyCode::Char('c') if k.modifiers.contains(KeyModifiers::CONTROL) => {
                        return Ok(());
                    }
                    KeyCode::Right | KeyCode::Down | KeyCode::Tab => {
                        selected = (selected + 1) % ids.len();
                    }
                    KeyCode::Left | KeyCode::Up | KeyCode::BackTab => {
                        selected = (selected + ids.len() - 1) % ids.len();
                    }
                    _ => {}
                }
                if selected != before {
                    snap = top.snapshot(&[ids[selected]], Duration::ZERO)?;
                    last = Instant::now();
                    continue;
                }
            }
            if last.elapsed() >= refresh {
                snap = top.snapshot(&[ids[selected]], Duration::ZERO)?;
                last = Instant::now();
            } else {
                top.drain()?;
            }
        }
    })();
    // Not `ratatui::restore`: it reports a failure with `eprintln!`, which panics when the
    // terminal (stderr too) is gone, and its panic hook then panics again: an abort that skips
    // dropping the node.
    let _ = ratatui::try_restore();
    result?;
    Ok(0)
}

/// Set once the terminal went away (its window closed).
static TERMINAL_GONE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Watches the terminal from a thread of its own: when it hangs up (its window closed),
/// [`detach_from_terminal`], and the loop ends like `q`.
fn watch_the_terminal() {
    let _ = std::thread::Builder::new()
        .name("top-terminal".into())
        .spawn(|| {
            loop {
                std::thread::sleep(Duration::from_millis(100));
                use rustix::event::{PollFd, PollFlags, Timespec, poll};
                let stdin = rustix::stdio::stdin();
                let mut fds = [PollFd::new(&stdin, PollFlags::IN)];
                let no_wait = Timespec {
                    tv_sec: 0,
                    tv_nsec: 0,
                };
                let _ = poll(&mut fds, Some(&no_wait));
                let gone = PollFlags::HUP | PollFlags::ERR | PollFlags::NVAL;
                if fds[0].revents().intersects(gone) {
                    detach_from_terminal();
                    return;
                }
            }
        });
}

/// The terminal is gone: stdin becomes an empty non-blocking pipe and stdout and stderr
/// /dev/null. Without that, crossterm 0.29 reads the terminal's end-of-file in a loop that
/// never returns (its unix event source does not stop at a read of 0 bytes), and ratatui's
/// restore and drop report their failed writes with `eprintln!`, which panics on a dead stderr,
/// twice (its panic hook restores again): an abort that skips dropping `top`'s node. Then the
/// loop sees [`TERMINAL_GONE`] and ends like `q`.
fn detach_from_terminal() {
    if TERMINAL_GONE.swap(true, std::sync::atomic::Ordering::Relaxed) {
        return;
    }
    // Each step is best effort: the terminal is gone and nothing could report a failure. The
    // pipe's write end stays open (leaked) so that its read end never reports end-of-file.
    use rustix::pipe::{PipeFlags, pipe_with};
    if let Ok((read, write)) = pipe_with(PipeFlags::NONBLOCK | PipeFlags::CLOEXEC) {
        let _ = rustix::stdio::dup2_stdin(&read);
        std::mem::forget(write);
    }
    use rustix::fs::{Mode, OFlags};
    if let Ok(null) = rustix::fs::open("/dev/null", OFlags::WRONLY | OFlags::CLOEXEC, Mode::empty())
    {
        let _ = rustix::stdio::dup2_stdout(&null);
        let _ = rustix::stdio::dup2_stderr(&null);
    }
}

/// The process table's columns and their widths (characters), on screen and in `--once`.
const PROCESS_COLUMNS: [&str; 11] = [
    "process",
    "drone",
    "pid",
    "state",
    "CPU %",
    "RSS MiB",
    "rate/s",
    "processed",
    "rejected",
    "restarts",
    "health",
];
const PROCESS_WIDTHS: [usize; 11] = [12, 5, 8, 9, 6, 8, 7, 10, 9, 8, 6];

/// One process's cells, in [`PROCESS_COLUMNS`] order.
fn process_cells(p: &ProcessRow) -> [String; 11] {
    let h = &p.health;
    [
        h.node.clone().unwrap_or_else(|| h.role.clone()),
        h.drone_id.to_string(),
        h.pid.to_string(),
        h.state.clone(),
        opt(p.cpu_percent, 1),
        opt(p.rss_mib, 1),
        opt(p.rate_per_s, 1),
        h.processed.to_string(),
        h.rejected.to_string(),
        h.restarts.to_string(),
        h.health_label().into(),
    ]
}

/// A latency in µs, in ms from 10 ms on (a loop through a delayed link takes hundreds).
fn latency(us: Option<u32>) -> String {
    match us {
        None => "-".into(),
        Some(us) if us >= 10_000 => format!("{:.1} ms", f64::from(us) / 1e3),
        Some(us) => format!("{us} µs"),
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

fn link_rows(d: &DroneRow) -> Vec<(&'static str, &LinkDirectionView)> {
    d.link
        .as_ref()
        .map(|l| vec![("downlink", &l.downlink), ("uplink", &l.uplink)])
        .unwrap_or_default()
}

fn drone_lines(d: &DroneRow, running: bool) -> Vec<String> {
    let s = &d.status;
    if !running {
        return vec!["the graph has stopped: its launcher is gone (q quits)".into()];
    }
    if !d.controller_answered {
        return vec![
            "the controller does not answer (restarting?)".into(),
            format!(
                "loop round trip p50 {}, p99 {}   failsafe {}",
                latency(s.loop_p50_us),
                latency(s.loop_p99_us),
                s.failsafe
            ),
        ];
    }
    let mut lines = vec![
        format!(
            "controller {}   GMVSS Ny = {}, λ = {}   P kp = {}   {} switches, {} retunes",
            s.controller, s.ny, s.lambda, s.kp, s.switches, s.retunes
        ),
        format!(
            "reference {:.3} m   last k = {}   y = {:.4} m   u = {:.4}   out of band {}",
            s.reference_m,
            s.last_k.map_or("-".into(), |k| k.to_string()),
            s.last_y_m,
            s.last_u,
            s.out_of_band
        ),
        format!(
            "loop round trip p50 {}, p99 {}   failsafe {}",
            latency(s.loop_p50_us),
            latency(s.loop_p99_us),
            s.failsafe
        ),
    ];
    if let Some(a) = &d.adaptive {
        lines.push(format!("self-tuning: {a}"));
    }
    lines
}

fn draw(f: &mut ratatui::Frame, snap: &Snapshot, selected: usize, drones: usize) {
    let d = snap.drones.first();
    let shown = d.map(|d| d.status.drone_id);
    // With many drones: the graph-wide processes and the selected drone's.
    let listed: Vec<&ProcessRow> = snap
        .processes
        .iter()
        .filter(|p| {
            drones == 1
                || Some(p.health.drone_id) == shown
                || p.health.role == "recorder"
                || p.health.role == "viewer"
        })
        .collect();
    let [head, procs, drone, link, _] = Layout::vertical([
        Constraint::Length(2),
        Constraint::Length(listed.len() as u16 + 3),
        Constraint::Length(if d.is_some_and(|d| d.adaptive.is_some()) {
            6
        } else {
            5
        }),
        Constraint::Length(5),
        Constraint::Min(0),
    ])
    .areas(f.area());
    f.render_widget(
        Paragraph::new(vec![
            Line::from(format!(
                "althold top — graph {:?}, launcher pid {}, run {}",
                snap.graph, snap.launcher_pid, snap.run_dir
            ))
            .bold(),
            Line::from(format!(
                "drone {} ({} of {drones}; ←/→ or Tab)   q quits",
                d.map_or(0, |d| d.status.drone_id),
                selected + 1
            )),
        ]),
        head,
    );
    let header = Row::new(PROCESS_COLUMNS).style(Style::new().add_modifier(Modifier::BOLD));
    let rows: Vec<Row> = listed.iter().map(|p| Row::new(process_cells(p))).collect();
    let widths = PROCESS_WIDTHS.map(|w| Constraint::Length(w as u16 + 1));
    f.render_widget(
        Table::new(rows, widths)
            .header(header)
            .block(Block::bordered().title(" processes ")),
        procs,
    );
    let lines: Vec<Line> = d
        .map(|d| drone_lines(d, snap.running))
        .unwrap_or_else(|| vec!["no drone".into()])
        .into_iter()
        .map(Line::from)
        .collect();
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" drone ")),
        drone,
    );
    let link_header = Row::new([
        "direction",
        "spec",
        "sent",
        "delivered",
        "lost",
        "dup",
        "in flight",
        "p50 ms",
        "p99 ms",
    ])
    .style(Style::new().add_modifier(Modifier::BOLD));
    let link_rows: Vec<Row> = d
        .map(link_rows)
        .unwrap_or_default()
        .into_iter()
        .map(|(name, l)| {
            Row::new([
                name.to_string(),
                if l.spec.is_empty() {
                    "clean".into()
                } else {
                    l.spec.clone()
                },
                l.sent.to_string(),
                l.delivered.to_string(),
                (l.dropped_by_model + l.dropped_by_limit).to_string(),
                l.duplicated.to_string(),
                l.queued.to_string(),
                format!("{:.1}", l.delay_p50_ms),
                format!("{:.1}", l.delay_p99_ms),
            ])
        })
        .collect();
    f.render_widget(
        Table::new(
            link_rows,
            [
                Constraint::Length(9),
                Constraint::Min(12),
                Constraint::Length(8),
                Constraint::Length(9),
                Constraint::Length(6),
                Constraint::Length(5),
                Constraint::Length(9),
                Constraint::Length(7),
                Constraint::Length(7),
            ],
        )
        .header(link_header)
        .block(Block::bordered().title(" link ")),
        link,
    );
}

/// `--once` without `--json`: the same figures as lines of text.
fn render_text(snap: &Snapshot) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "graph {:?}, launcher pid {}, run {}",
        snap.graph, snap.launcher_pid, snap.run_dir
    );
    let line = |cells: &[&str]| {
        let padded: Vec<String> = cells
            .iter()
            .zip(PROCESS_WIDTHS)
            .map(|(c, w)| format!("{c:<w$}"))
            .collect();
        padded.join(" ").trim_end().to_string()
    };
    let _ = writeln!(out, "{}", line(&PROCESS_COLUMNS));
    for p in &snap.processes {
        let cells = process_cells(p);
        let cells: Vec<&str> = cells.iter().map(String::as_str).collect();
        let _ = writeln!(out, "{}", line(&cells));
    }
    for d in &snap.drones {
        let _ = writeln!(out, "drone {}:", d.status.drone_id);
        for l in drone_lines(d, snap.running) {
            let _ = writeln!(out, "  {l}");
        }
        for (name, l) in link_rows(d) {
            let _ = writeln!(
                out,
                "  {name:<9} {:<24} sent {} delivered {} lost {} dup {} in flight {} delay p50 {:.1} ms p99 {:.1} ms",
                if l.spec.is_empty() { "clean" } else { &l.spec },
                l.sent,
                l.delivered,
                l.dropped_by_model + l.dropped_by_limit,
                l.duplicated,
                l.queued,
                l.delay_p50_ms,
                l.delay_p99_ms
            );
        }
    }
    out
}
