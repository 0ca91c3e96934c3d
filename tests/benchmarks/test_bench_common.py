"""benchmarks/common.py: every benchmark describes its machine under the same keys."""

import time

from helpers.benchmark_module import load_benchmark

common = load_benchmark("common")

KEYS = ["platform", "cpu_model", "cpu_count", "python", "numpy", "jax", "device", "load_avg"]


def test_machine_has_the_one_key_schema_with_extras_last():
    out = common.machine(device="none (TPU compile only)", libtpu="0.0.0")
    assert list(out) == KEYS + ["libtpu"]
    assert out["device"] == "none (TPU compile only)" and out["libtpu"] == "0.0.0"
    assert isinstance(out["cpu_count"], int) and len(out["load_avg"]) == 3
    bare = common.machine(with_jax=False)
    assert list(bare) == KEYS and bare["jax"] is None and bare["device"] is None


def test_machine_busy_seconds_count_this_process_work():
    # /proc/stat's busy total includes our own CPU time (ticks of 10 ms: allow two). The loop
    # runs until this process has spent 0.2 s of CPU, however fast the CPU is.
    before, own = common.machine_busy_s(), time.process_time()
    total, spent = 0, 0.0
    while spent < 0.2:
        for i in range(100_000):
            total += i
        spent = time.process_time() - own
    assert common.machine_busy_s() - before >= spent - 0.02


def _script(tmp_path, body: str) -> str:
    path = tmp_path / "worker.py"
    path.write_text("import json, sys, time\nspec = json.loads(sys.argv[2])\n" + body)
    return str(path)


def test_run_worker_merges_the_last_json_line_over_the_spec(tmp_path):
    script = _script(tmp_path, 'print("noise")\nprint(json.dumps({"out": spec["x"] + 1, "x": 5}))')
    assert common.run_worker(script, {"x": 1, "k": "a"}, {}, 60) == {"x": 5, "k": "a", "out": 2}


def test_run_worker_reports_the_last_error_line_else_the_last_line_and_a_timeout(tmp_path):
    failing = _script(
        tmp_path,
        'print("ValueError: bad", file=sys.stderr)\nprint("end", file=sys.stderr)\nsys.exit(3)',
    )
    assert common.run_worker(failing, {"x": 1}, {}, 60) == {"x": 1, "error": "ValueError: bad"}
    plain = _script(
        tmp_path, 'print("first", file=sys.stderr)\nprint("last", file=sys.stderr)\nsys.exit(1)'
    )
    assert common.run_worker(plain, {}, {}, 60) == {"error": "last"}
    silent = _script(tmp_path, "sys.exit(4)")
    assert common.run_worker(silent, {}, {}, 60) == {"error": "exit 4"}
    slow = _script(tmp_path, "time.sleep(30)")
    assert common.run_worker(slow, {}, {}, 1) == {"error": "timeout after 1 s"}
