//! The one reader of `/proc` (`top`, `bench` and the launcher): a process's state, parent and
//! CPU time, how long it waited for a CPU, its resident memory and command line, and the
//! machine's CPU time. The graph runs on Linux, and
//! `/proc` is how Linux tells these; a process that is gone reads as `None`.

/// What `/proc/PID/stat` says of a process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stat {
    /// R, S, D, Z, T, …
    pub state: char,
    pub ppid: u32,
    /// User + system CPU time, in [`ticks_per_second`] units.
    pub cpu_ticks: u64,
}

impl Stat {
    /// It exists and is not a zombie.
    pub fn runs(&self) -> bool {
        self.state != 'Z'
    }
}

/// Parses a `/proc/PID/stat` line. The command (field 2) is in parentheses and may hold spaces
/// and parentheses itself, so the fields are counted from the last `)`.
fn parse_stat(line: &str) -> Option<Stat> {
    let rest = line.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    // After the command: state is field 3, ppid 4, utime 14 and stime 15 (1-based).
    Some(Stat {
        state: f.first()?.chars().next()?,
        ppid: f.get(1)?.parse().ok()?,
        cpu_ticks: f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?,
    })
}

/// Process `pid`'s stat, if it exists.
pub fn stat(pid: u32) -> Option<Stat> {
    parse_stat(&std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?)
}

/// How long the threads of process `pid` have waited, runnable, for a CPU (ns; the second field
/// of each `/proc/PID/task/TID/schedstat`): time it wanted to run and the machine did not let it.
pub fn cpu_wait_ns(pid: u32) -> Option<u64> {
    Some(cpu_sched_ns(pid)?.wait_ns)
}

/// What the scheduler says of a process's threads, summed (`/proc/PID/task/TID/schedstat`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Sched {
    /// Time on a CPU (ns; the first field).
    pub run_ns: u64,
    /// Time runnable and waiting for a CPU (ns; the second field).
    pub wait_ns: u64,
}

/// Process `pid`'s [`Sched`], if it exists.
pub fn cpu_sched_ns(pid: u32) -> Option<Sched> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).ok()?;
    let mut sum = Sched::default();
    for t in tasks.flatten() {
        let Ok(s) = std::fs::read_to_string(t.path().join("schedstat")) else {
            continue;
        };
        let mut f = s.split_whitespace().map(|v| v.parse::<u64>().unwrap_or(0));
        sum.run_ns += f.next().unwrap_or(0);
        sum.wait_ns += f.next().unwrap_or(0);
    }
    Some(sum)
}

/// Resident memory of `pid` in KiB (`/proc/PID/statm`'s second field, in pages).
pub fn rss_kib(pid: u32) -> Option<u64> {
    let statm = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: u64 = statm.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * rustix::param::page_size().max(4096) as u64 / 1024)
}

/// `pid`'s command line, argument by argument.
pub fn cmdline(pid: u32) -> Option<Vec<String>> {
    let raw = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    Some(
        raw.split(|&b| b == 0)
            .filter(|a| !a.is_empty())
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect(),
    )
}

/// Every process's pid.
pub fn pids() -> Vec<u32> {
    std::fs::read_dir("/proc")
        .map(|dir| {
            dir.flatten()
                .filter_map(|e| e.file_name().to_str().and_then(|s| s.parse().ok()))
                .collect()
        })
        .unwrap_or_default()
}

/// (busy, total) CPU time of the whole machine, in ticks, from `/proc/stat`'s first line.
pub fn machine_ticks() -> (u64, u64) {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let Some(line) = stat.lines().next() else {
        return (0, 0);
    };
    let v: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    let total: u64 = v.iter().sum();
    let idle = v.get(3).copied().unwrap_or(0) + v.get(4).copied().unwrap_or(0);
    (total - idle, total)
}

/// The CPU's model name (`/proc/cpuinfo`) and the memory in GiB (`/proc/meminfo`).
pub fn cpu_and_memory() -> (String, f64) {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name"))
        .and_then(|l| l.split(':').nth(1))
        .unwrap_or("unknown CPU")
        .trim()
        .to_string();
    let mem_gib = std::fs::read_to_string("/proc/meminfo")
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("MemTotal:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0 / 1024.0);
    (model, mem_gib)
}

/// Clock ticks per second of `/proc` CPU times.
pub fn ticks_per_second() -> f64 {
    match rustix::param::clock_ticks_per_second() {
        0 => 100.0,
        t => t as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_command_with_spaces_and_parentheses_is_read_past() {
        let line = "4242 (my (odd) node) S 17 4242 4242 0 -1 4194560 300 0 0 0 25 7 0 0 20 0 1 0 \
                    123 4096 100";
        assert_eq!(
            parse_stat(line),
            Some(Stat {
                state: 'S',
                ppid: 17,
                cpu_ticks: 32
            })
        );
        assert_eq!(parse_stat("garbage"), None);
    }

    #[test]
    fn this_process_is_read() {
        let me = std::process::id();
        let s = stat(me).expect("our own stat");
        assert!(s.runs());
        assert!(rss_kib(me).is_some_and(|k| k > 0));
        assert!(cmdline(me).is_some_and(|c| !c.is_empty()));
        // It has run (it is running this), and a process that is gone reads as nothing.
        assert!(cpu_sched_ns(me).is_some_and(|s| s.run_ns > 0));
        assert_eq!(cpu_sched_ns(u32::MAX), None);
        assert!(pids().contains(&me));
        let (busy, total) = machine_ticks();
        assert!(total >= busy && total > 0);
    }
}
