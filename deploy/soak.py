#!/usr/bin/env python3
"""Soak benchmark (not a test): train on loopback for MINUTES while killing and restarting actors every 30 s and
restarting the learner twice; then report updates lost, learner RSS, the throughput dip and checkpoint health.

    cargo build --release && deploy/soak.py [--minutes 15] [--actors 2]

Uses the release binaries in target/release. Prints a Markdown summary (pasted into BENCHMARKS.md) and leaves
the run dir, logs and the samples (soak.csv) in the directory it names.
"""

import argparse
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request

BIN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "target", "release")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


class Soak:
    def __init__(self, work, actors):
        self.work = work
        self.port, self.metrics_port = free_port(), free_port()
        self.run_dir = os.path.join(work, "run")
        self.learner = None
        self.learner_log = open(os.path.join(work, "learner.log"), "ab")
        self.actors = [None] * actors
        self.actor_logs = [open(os.path.join(work, f"actor-{i}.log"), "ab") for i in range(actors)]
        self.restarts = []

    def metric(self, name):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=2) as r:
                text = r.read().decode()
        except OSError:
            return None
        for line in text.splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[0] == name:
                return float(parts[1])
        return None

    def start_learner(self):
        args = [os.path.join(BIN, "learner"), "serve", "--listen", f"127.0.0.1:{self.port}", "--metrics",
                f"127.0.0.1:{self.metrics_port}", "--run-dir", self.run_dir, "--checkpoint-every", "50"]
        self.learner = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=self.learner_log)
        deadline = time.time() + 60
        while self.metric("vsn_learner_actors_connected") is None and self.learner.poll() is None:
            # The gauge exists once the endpoint answers and any actor subscribed; the endpoint answering is enough.
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=1).read()
                break
            except OSError:
                if time.time() > deadline:
                    sys.exit("the learner did not come up")
                time.sleep(0.2)

    def start_actor(self, i):
        args = [os.path.join(BIN, "actor"), "--learner", f"http://127.0.0.1:{self.port}", "--id", f"soak-{i}"]
        self.actors[i] = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=self.actor_logs[i])

    def restart_learner(self):
        before = self.metric("vsn_learner_weight_version")
        self.learner.send_signal(signal.SIGTERM)
        self.learner.wait(timeout=60)
        log = open(os.path.join(self.work, "learner.log"), errors="replace").read()
        stopped = [int(v) for v in re.findall(r"final checkpoint written .*version=(\d+)", log)][-1]
        down_at = time.time()
        self.start_learner()
        time.sleep(1.0)
        log = open(os.path.join(self.work, "learner.log"), errors="replace").read()
        resumed = [int(v) for v in re.findall(r"resumed from checkpoint .*version=(\d+)", log)][-1]
        self.restarts.append({"at": down_at, "seen_before": before, "stopped": stopped, "resumed": resumed})

    def stop(self):
        for actor in self.actors:
            if actor and actor.poll() is None:
                actor.send_signal(signal.SIGTERM)
        for actor in self.actors:
            if actor:
                actor.wait(timeout=60)
        self.learner.send_signal(signal.SIGTERM)
        self.learner.wait(timeout=60)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=15)
    parser.add_argument("--actors", type=int, default=2)
    args = parser.parse_args()
    work = tempfile.mkdtemp(prefix="vsn-soak-")
    soak = Soak(work, args.actors)
    soak.start_learner()
    for i in range(args.actors):
        soak.start_actor(i)

    duration = args.minutes * 60
    start = time.time()
    learner_restarts = [start + duration / 3, start + 2 * duration / 3]
    next_kill, kills, victim = start + 30, 0, 0
    samples = []  # (t, version, updates, rss KiB, learner pid)
    while time.time() - start < duration:
        now = time.time()
        if learner_restarts and now >= learner_restarts[0]:
            learner_restarts.pop(0)
            soak.restart_learner()
        if now >= next_kill:
            soak.actors[victim].send_signal(signal.SIGKILL)
            soak.actors[victim].wait()
            soak.start_actor(victim)
            kills += 1
            victim = (victim + 1) % args.actors
            next_kill += 30
        samples.append((now - start, soak.metric("vsn_learner_weight_version"),
                        soak.metric("vsn_learner_updates_applied_total"), rss_kib(soak.learner.pid),
                        soak.learner.pid))
        time.sleep(5)
    final_version = soak.metric("vsn_learner_weight_version")
    end_rss = rss_kib(soak.learner.pid)
    soak.stop()

    with open(os.path.join(work, "soak.csv"), "w") as f:
        f.write("t_s,version,updates,rss_kib,pid\n")
        for row in samples:
            f.write(",".join("" if v is None else str(v) for v in row) + "\n")

    # Throughput per 5 s sample from the version (monotone across restarts when nothing is lost).
    rates = []
    for (t0, v0, *_), (t1, v1, *_) in zip(samples, samples[1:]):
        if v0 is not None and v1 is not None and t1 > t0:
            rates.append((t1, (v1 - v0) / (t1 - t0)))
    steady = statistics.median(r for _, r in rates)
    dips = []
    for restart in soak.restarts:
        t = restart["at"] - start
        window = [r for (tr, r) in rates if t - 1 <= tr <= t + 25]
        dips.append(min(window) if window else float("nan"))
    pids = []
    for _, _, _, rss, pid in samples:
        if not pids or pids[-1][0] != pid:
            pids.append([pid, rss, rss])
        pids[-1][2] = rss
    first_rss = next((rss for t, _, _, rss, pid in samples if t >= 30 and pid == samples[0][4]), samples[0][3])

    # Every checkpoint left must read back: evaluate each for one episode.
    unreadable = []
    checkpoints = sorted(os.listdir(os.path.join(soak.run_dir, "checkpoints")))
    for name in checkpoints:
        path = os.path.join(soak.run_dir, "checkpoints", name)
        result = subprocess.run([os.path.join(BIN, "learner"), "eval", "--checkpoint", path, "--episodes", "1",
                                 "--policy", "rl-deterministic"], capture_output=True)
        if result.returncode != 0:
            unreadable.append(name)
    log = open(os.path.join(work, "learner.log"), errors="replace").read()
    refused = log.count("checkpoint refused")

    lost = [r["stopped"] - r["resumed"] for r in soak.restarts]
    print(f"## Soak: {args.minutes:g} minutes, {args.actors} actors (work dir {work})\n")
    print("| measure | value |\n| --- | --- |")
    print(f"| actor kills (SIGKILL, restarted) | {kills} |")
    print(f"| learner restarts (SIGTERM, restarted) | {len(soak.restarts)} |")
    for i, r in enumerate(soak.restarts):
        print(f"| restart {i + 1}: version at stop / resumed | {r['stopped']} / {r['resumed']} |")
    print(f"| updates lost | {sum(lost)} |")
    print(f"| final version | {final_version:.0f} |")
    print(f"| learner RSS, first process at 30 s / last process at end | {first_rss / 1024:.1f} MiB / "
          f"{end_rss / 1024:.1f} MiB ({100 * (end_rss - first_rss) / first_rss:+.1f}%) |")
    for pid, a, b in pids:
        print(f"| learner pid {pid}: RSS first / last sample | {a / 1024:.1f} / {b / 1024:.1f} MiB |")
    print(f"| steady throughput (median of 5 s windows) | {steady:.1f} updates/s |")
    print(f"| lowest 5 s window within 25 s of each learner restart | "
          f"{', '.join(f'{d:.1f}' for d in dips)} updates/s |")
    print(f"| checkpoints left / unreadable | {len(checkpoints)} / {len(unreadable)} |")
    print(f"| 'checkpoint refused' in the learner log | {refused} |")


if __name__ == "__main__":
    main()
