//! Issue 37: docs that cannot rot. The guide (`docs/*.md`) and the README mark the shell blocks a
//! reader can paste as they are with `<!-- runnable -->` (or `<!-- runnable: prints "TEXT" … -->`,
//! naming what the output must show) on the line before the fence; these tests run each one with
//! the built binary as `althold` on PATH and check its exit code and output. Every `althold
//! COMMAND --flag` the docs show must exist in that command's `--help`, every command of
//! `althold --help` must appear in the docs, the configuration reference must be `althold
//! config`'s output, and each chapter must be one link from the README.

use althold_tests::{Share, share};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_althold-under-test");

/// How long one block may take (a debug build; the longest is a 15 s real-time flight).
const BLOCK_TIMEOUT: Duration = Duration::from_secs(240);

/// A fenced code block of a doc file.
#[derive(Debug, Clone)]
struct Block {
    file: String,
    /// 1-based line of its opening fence.
    line: usize,
    body: String,
    /// `Some(texts)` if marked runnable: what its output must contain.
    runnable: Option<Vec<String>>,
}

impl Block {
    /// A block that flies in real time: an `althold up` without `--lockstep`.
    fn real_time(&self) -> bool {
        self.body
            .lines()
            .any(|l| l.contains("althold up") && !l.contains("--lockstep"))
    }

    fn at(&self) -> String {
        format!("{}:{}", self.file, self.line)
    }
}

/// The README and every chapter of the guide, in a fixed order.
fn doc_files() -> Vec<PathBuf> {
    let root = althold_tests::repo_root();
    let mut files: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("docs/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    files.sort();
    files.insert(0, root.join("README.md"));
    files
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn name_of(p: &Path) -> String {
    let root = althold_tests::repo_root();
    p.strip_prefix(&root).unwrap_or(p).display().to_string()
}

/// `<!-- runnable: prints "a" "b" -->` → the quoted texts; `<!-- runnable -->` → none.
fn marker(line: &str) -> Option<Vec<String>> {
    let inner = line
        .trim()
        .strip_prefix("<!--")?
        .strip_suffix("-->")?
        .trim();
    let rest = inner.strip_prefix("runnable")?;
    let prints = rest.trim().strip_prefix(':').map_or("", |r| {
        r.trim()
            .strip_prefix("prints")
            .unwrap_or_else(|| panic!("a runnable marker says `prints \"…\"`: {line}"))
    });
    Some(
        prints
            .split('"')
            .skip(1)
            .step_by(2)
            .map(str::to_string)
            .collect(),
    )
}

fn blocks(file: &Path) -> Vec<Block> {
    let text = read(file);
    let mut out = Vec::new();
    let mut lines = text.lines().enumerate().peekable();
    let mut last_nonblank = "";
    while let Some((i, line)) = lines.next() {
        if let Some(fence) = line.trim_start().strip_prefix("```") {
            let _info = fence;
            let runnable = marker(last_nonblank);
            let mut body = String::new();
            for (_, l) in lines.by_ref() {
                if l.trim_start().starts_with("```") {
                    break;
                }
                body.push_str(l);
                body.push('\n');
            }
            out.push(Block {
                file: name_of(file),
                line: i + 1,
                body,
                runnable,
            });
            last_nonblank = "";
            continue;
        }
        if !line.trim().is_empty() {
            last_nonblank = line;
        }
    }
    out
}

fn all_blocks() -> Vec<Block> {
    doc_files().iter().flat_map(|f| blocks(f)).collect()
}

/// Every `--name NAME` of a block made unique to this run (so that blocks, tests and a reader's
/// own graphs never share a graph), and the names it made.
fn unique_names(body: &str, suffix: &str) -> (String, Vec<String>) {
    let mut names = Vec::new();
    let mut out = String::new();
    let mut rest = body;
    while let Some(i) = rest.find("--name ") {
        let (head, tail) = rest.split_at(i + "--name ".len());
        out.push_str(head);
        let end = tail
            .find(|c: char| c.is_whitespace() || c == ';' || c == '&' || c == '|')
            .unwrap_or(tail.len());
        let name = format!("{}{suffix}", &tail[..end]);
        out.push_str(&name);
        if !names.contains(&name) {
            names.push(name);
        }
        rest = &tail[end..];
    }
    out.push_str(rest);
    (out, names)
}

/// A folder whose `althold` is the binary under test.
fn bin_dir() -> PathBuf {
    let dir = althold_tests::temp_dir(&althold_tests::unique_name("docbin"));
    std::os::unix::fs::symlink(BIN, dir.join("althold")).expect("symlink althold");
    dir
}

/// Runs `block` in `dir` with bash (`set -euo pipefail`), in a process group of its own that is
/// killed afterwards, and removes the iceoryx2 resources of every graph it named. Returns an
/// error that says what failed and shows the output.
fn run_block(block: &Block, dir: &Path, bin: &Path) -> Result<(), String> {
    let suffix = althold_tests::unique_name("doc");
    let (script, names) = unique_names(&block.body, &suffix);
    // `cmd | head` makes cmd die of SIGPIPE whenever head is done first: under pipefail the
    // block would fail by timing (seen in CI). Write to a file, or grep, instead.
    if block.body.contains("| head") {
        return Err(format!(
            "{}: a runnable block pipes into head, which fails it by timing (SIGPIPE under \
             pipefail): write to a file instead",
            block.at()
        ));
    }
    if block.body.contains("althold up") && names.is_empty() {
        return Err(format!(
            "{}: a runnable block that starts a graph gives it a --name (the default name is \
             shared by everything on the machine)",
            block.at()
        ));
    }
    let log = dir.join(format!("block-{}.log", block.line));
    let out = std::fs::File::create(&log).expect("log file");
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut child = Command::new("bash")
        .arg("-c")
        .arg(format!("set -euo pipefail\n{script}"))
        .current_dir(dir)
        .env("PATH", path)
        .stdin(Stdio::null())
        .stdout(out.try_clone().expect("log"))
        .stderr(out)
        .process_group(0)
        .spawn()
        .expect("start bash");
    let pgid = child.id();
    let start = Instant::now();
    let status = loop {
        if let Ok(Some(s)) = child.try_wait() {
            break Some(s);
        }
        if start.elapsed() > BLOCK_TIMEOUT {
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // Whatever the block left running (a background `up` after a failure) goes with its group.
    let _ = althold_runtime::sys::signal_group(pgid, althold_runtime::sys::Signal::TERM);
    // The launcher's children are in a group of their own and follow it (PR_SET_PDEATHSIG).
    let all_gone = || {
        names
            .iter()
            .all(|n| althold_runtime::node::alive_nodes(n).is_ok_and(|alive| alive == 0))
    };
    let gone = althold_tests::wait_until(Duration::from_secs(10), all_gone);
    if !gone {
        let _ = althold_runtime::sys::signal_group(pgid, althold_runtime::sys::Signal::KILL);
    }
    let _ = child.kill();
    let _ = child.wait();
    for name in &names {
        althold_tests::wait_until(Duration::from_secs(5), || {
            matches!(
                althold_runtime::node::remove_graph_resources(name),
                Ok(true)
            )
        });
    }
    if !gone {
        return Err(format!(
            "{}: processes of its graphs outlived it",
            block.at()
        ));
    }
    let output = std::fs::read_to_string(&log).unwrap_or_default();
    let shown = || format!("--- the block ---\n{script}--- its output ---\n{output}");
    match status {
        None => return Err(format!("{} timed out\n{}", block.at(), shown())),
        Some(s) if !s.success() => return Err(format!("{} failed: {s}\n{}", block.at(), shown())),
        Some(_) => {}
    }
    let wanted = block.runnable.as_deref().unwrap_or_default();
    if let Some(missing) = wanted.iter().find(|w| !output.contains(w.as_str())) {
        return Err(format!(
            "{}: the output does not show {missing:?}\n{}",
            block.at(),
            shown()
        ));
    }
    let left = names
        .iter()
        .flat_map(|n| althold_tests::shm_leftovers(n))
        .collect::<Vec<_>>();
    if !left.is_empty() {
        return Err(format!(
            "{} left shared memory behind: {left:?}",
            block.at()
        ));
    }
    Ok(())
}

/// Runs `blocks` one after another, those of a file in one folder (a later block may read what
/// an earlier one recorded), and returns every failure.
fn run_in_order(blocks: &[Block]) -> Vec<String> {
    let bin = bin_dir();
    let mut dirs = std::collections::BTreeMap::new();
    let mut failures = Vec::new();
    for b in blocks {
        let dir = dirs
            .entry(b.file.clone())
            .or_insert_with(|| althold_tests::temp_dir(&althold_tests::unique_name("docrun")))
            .clone();
        if let Err(e) = run_block(b, &dir, &bin) {
            failures.push(e);
        }
    }
    for d in dirs.values() {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_dir_all(&bin);
    failures
}

fn runnable(real_time: bool) -> Vec<Block> {
    all_blocks()
        .into_iter()
        .filter(|b| b.runnable.is_some() && b.real_time() == real_time)
        .collect()
}

/// Every runnable block that flies in lockstep (or flies nothing) runs and shows what it says.
#[test]
fn every_runnable_lockstep_block_of_the_docs_runs() {
    let _share = share(Share::Heavy);
    let blocks = runnable(false);
    assert!(blocks.len() >= 10, "only {} runnable blocks", blocks.len());
    let failures = run_in_order(&blocks);
    eprintln!(
        "{} runnable lockstep blocks, {} failed",
        blocks.len(),
        failures.len()
    );
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

/// Every runnable block that flies in real time runs (each a flight of its own, at once).
#[cfg(feature = "realtime")]
#[test]
fn every_runnable_real_time_block_of_the_docs_runs() {
    let blocks = runnable(true);
    assert!(blocks.len() >= 3, "only {} real-time blocks", blocks.len());
    let failures: Vec<String> = std::thread::scope(|s| {
        let runs: Vec<_> = blocks
            .iter()
            .map(|b| {
                s.spawn(move || {
                    let _share = share(Share::Flight);
                    run_in_order(std::slice::from_ref(b))
                })
            })
            .collect();
        runs.into_iter()
            .flat_map(|r| r.join().expect("block thread"))
            .collect()
    });
    eprintln!(
        "{} runnable real-time blocks, {} failed",
        blocks.len(),
        failures.len()
    );
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

/// The runner itself fails a broken block: a renamed command, a flag that does not exist, and an
/// output that does not show what the marker names.
#[test]
fn a_broken_block_fails_the_docs_test() {
    let _share = share(Share::Light);
    let block = |body: &str, prints: &[&str]| Block {
        file: "broken.md".into(),
        line: 1,
        body: body.into(),
        runnable: Some(prints.iter().map(|s| s.to_string()).collect()),
    };
    let cases = [
        block("althold desing\n", &[]),
        block("althold design --jsn\n", &[]),
        block("althold design\n", &["no such text"]),
        block("althold design | head -1\n", &[]),
        block("althold up --lockstep --steps 10 --record runs/x\n", &[]),
    ];
    for case in &cases {
        let failures = run_in_order(std::slice::from_ref(case));
        assert_eq!(failures.len(), 1, "{:?} passed", case.body);
    }
    assert!(
        run_in_order(&[block("althold design\n", &["closed-loop check"])]).is_empty(),
        "a good block failed"
    );
}

/// The commands of `althold --help` (or of `althold CMD --help` with `cmd`).
fn subcommands(cmd: &[&str]) -> Vec<String> {
    let mut args = cmd.to_vec();
    args.push("--help");
    let (code, out, err) = althold_tests::cli(Path::new(BIN), &args);
    assert_eq!(code, 0, "{args:?}: {err}");
    out.split_once("Commands:\n")
        .map(|(_, rest)| {
            rest.lines()
                .take_while(|l| l.starts_with("  "))
                .filter_map(|l| l.split_whitespace().next())
                .filter(|c| *c != "help")
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default()
}

fn help(cmd: &[String]) -> String {
    let mut args: Vec<&str> = cmd.iter().map(String::as_str).collect();
    args.push("--help");
    let (code, out, err) = althold_tests::cli(Path::new(BIN), &args);
    assert_eq!(code, 0, "{args:?}: {err}");
    out
}

/// Every `althold CMD [SUB] … --flag` written in the docs (code blocks and inline code): the
/// command path and its flags, with where it was written.
fn written_commands() -> Vec<(String, Vec<String>, Vec<String>)> {
    let top = subcommands(&[]);
    let mut subs = std::collections::HashMap::new();
    let mut out = Vec::new();
    for file in doc_files() {
        let text = read(&file);
        // Lines joined where a shell line continues.
        let text = text.replace("\\\n", " ");
        for (i, line) in text.lines().enumerate() {
            let tokens: Vec<&str> = line.split_whitespace().collect();
            for (j, t) in tokens.iter().enumerate() {
                let word = t.trim_start_matches(['`', '(', '"']);
                if !(word == "althold" || word.ends_with("/althold")) {
                    continue;
                }
                let Some(cmd) = tokens
                    .get(j + 1)
                    .map(|c| c.trim_end_matches(['`', ')', ',']))
                else {
                    continue;
                };
                if !top.iter().any(|c| c == cmd) {
                    continue;
                }
                let mut path = vec![cmd.to_string()];
                let nested = subs
                    .entry(cmd.to_string())
                    .or_insert_with(|| subcommands(&[cmd]))
                    .clone();
                let mut k = j + 2;
                if let Some(sub) = tokens.get(k).map(|s| s.trim_end_matches(['`', ')', ',']))
                    && nested.iter().any(|c| c == sub)
                {
                    path.push(sub.to_string());
                    k += 1;
                }
                let mut flags = Vec::new();
                for t in &tokens[k.min(tokens.len())..] {
                    if ["|", "||", "&&", "&", ";", "--", ">", "2>&1"].contains(t)
                        || t.starts_with('#')
                        || t.starts_with('>')
                        || t.contains('`') && !t.starts_with("--")
                    {
                        break;
                    }
                    if let Some(flag) = t.strip_prefix("--") {
                        let flag: String = flag
                            .chars()
                            .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                            .collect();
                        if !flag.is_empty() {
                            flags.push(format!("--{flag}"));
                        }
                        if t.ends_with('`') {
                            break;
                        }
                    }
                }
                out.push((format!("{}:{}", name_of(&file), i + 1), path, flags));
            }
        }
    }
    out
}

/// A command renamed or a flag dropped in the code fails here until the docs follow; a command
/// added to the CLI must be documented.
#[test]
fn the_docs_name_only_commands_and_flags_that_exist_and_every_command() {
    let _share = share(Share::Light);
    // `althold bench --help` is althold-bench's.
    althold_tests::build_bench(Path::new(BIN));
    let written = written_commands();
    assert!(written.len() > 80, "only {} commands found", written.len());
    let mut helps = std::collections::HashMap::new();
    let mut wrong = Vec::new();
    for (at, path, flags) in &written {
        let h = helps.entry(path.clone()).or_insert_with(|| help(path));
        for f in flags {
            let known = h.match_indices(f.as_str()).any(|(i, _)| {
                !h[i + f.len()..].starts_with(|c: char| c.is_ascii_alphanumeric() || c == '-')
            });
            if !known {
                wrong.push(format!("{at}: `althold {}` has no {f}", path.join(" ")));
            }
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
    for cmd in subcommands(&[]).iter().filter(|c| *c != "node") {
        assert!(
            written.iter().any(|(_, p, _)| &p[0] == cmd),
            "`althold {cmd}` is in --help but nowhere in the docs"
        );
    }
}

/// docs/configuration.md holds `althold config`'s output, as it prints it now.
#[test]
fn the_configuration_reference_is_the_config_command_output() {
    let _share = share(Share::Light);
    let (code, out, err) = althold_tests::cli(Path::new(BIN), &["config"]);
    assert_eq!(code, 0, "{err}");
    althold_tests::assert_doc_block_is("docs/configuration.md", "toml", &out, "althold config");
}

/// Each chapter of the guide is one link from the README, and every chapter is in SUMMARY.md
/// (what `mdbook` builds).
#[test]
fn every_chapter_is_one_link_from_the_readme_and_in_the_book() {
    let _share = share(Share::Light);
    let root = althold_tests::repo_root();
    let readme = read(&root.join("README.md"));
    let summary = read(&root.join("docs/SUMMARY.md"));
    let lines = readme.lines().count();
    assert!(lines <= 150, "README.md has {lines} lines (at most 150)");
    let arch = std::fs::metadata(root.join("ARCHITECTURE.md"))
        .unwrap()
        .len();
    assert!(
        arch <= 25 * 1024,
        "ARCHITECTURE.md is {arch} bytes (at most 25 KB)"
    );
    for file in doc_files().iter().skip(1) {
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        if name == "SUMMARY.md" {
            continue;
        }
        assert!(
            summary.contains(&format!("({name})")),
            "docs/{name} is not in docs/SUMMARY.md"
        );
        if name != "internals.md" && name != "node-protocol.md" {
            assert!(
                readme.contains(&format!("(docs/{name}")),
                "README.md does not link docs/{name}"
            );
        }
    }
}
