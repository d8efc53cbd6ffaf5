"""regomech.execution.slurm against the real one-node Slurm cluster (.ci/slurm_up.sh brings it up).

The cluster tests skip when ``slurm_available()`` is false; the script-rendering tests need no
cluster (they only render text) and run everywhere.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from regomech.errors import ExecutorError
from regomech.execution.slurm import (
    SlurmOptions,
    SlurmOptionsError,
    cancel,
    job_states,
    render_array_script,
    slurm_available,
    submit,
    wait,
)

# cluster tests are marked slurm by the `cluster` fixture they use (conftest.pytest_collection_modifyitems)

WAIT_S = 120.0
LIGGGHTS = Path("/usr/bin/liggghts")


@pytest.fixture(scope="module")
def cluster() -> None:
    """Skip unless a Slurm node is up (start one with `sudo .ci/slurm_up.sh`)."""
    if not slurm_available():
        pytest.skip(
            "no Slurm cluster: sinfo is missing or shows no idle/mixed node "
            "(run .ci/slurm_up.sh as root to start the local one-node cluster)"
        )


@pytest.fixture
def job_dir(tmp_path: Path) -> Path:
    # pytest's tmp_path is local to this machine; fine for the one-node cluster.
    d = tmp_path / "job"
    d.mkdir()
    return d


def _render(commands: list[str], job_dir: Path, **opts: object) -> Path:
    options = SlurmOptions(time_limit="00:05:00", job_name="rm-test", **opts)  # type: ignore[arg-type]
    script = job_dir / "array.sbatch"
    script.parent.mkdir(parents=True, exist_ok=True)
    script.write_text(render_array_script(commands, options, job_dir / "logs", job_dir))
    return script


def _submit_array(commands: list[str], job_dir: Path, **opts: object) -> str:
    return submit(_render(commands, job_dir, **opts))


def _read_float(path: Path) -> float:
    return float(path.read_text().strip())


# ---------------------------------------------------------------------------------------------
# cluster tests
# ---------------------------------------------------------------------------------------------


def test_array_of_three_completes(cluster: None, job_dir: Path) -> None:
    commands = [f'echo "$SLURM_ARRAY_TASK_ID" > out_{i}.txt' for i in range(3)]
    if LIGGGHTS.exists():
        commands[0] += f" && ({LIGGGHTS} -h | head -1) > liggghts.txt"
    job = _submit_array(commands, job_dir, mem_per_task="100M")
    assert job.isdigit()

    states = wait(job, poll_s=1.0, timeout_s=WAIT_S)

    assert states == {f"{job}_{i}": "COMPLETED" for i in range(3)}
    for i in range(3):
        assert (job_dir / f"out_{i}.txt").read_text().strip() == str(i)
        assert (job_dir / "logs" / f"{job}_{i}.out").exists()
        assert (job_dir / "logs" / f"{job}_{i}.err").exists()
    if LIGGGHTS.exists():
        assert (job_dir / "liggghts.txt").read_text().strip()
    # finished tasks stay queryable (MinJobAge) one by one and through the array id
    assert job_states([f"{job}_1"]) == {f"{job}_1": "COMPLETED"}
    assert job_states(job) == states


def test_dependency_afterok_starts_after_parent(cluster: None, job_dir: Path) -> None:
    a_dir, b_dir = job_dir / "a", job_dir / "b"
    stamp = "date +%s.%N"
    a = _submit_array([f"sleep 3; {stamp} > end.txt"], a_dir)
    b = submit(_render([f"{stamp} > start.txt"], b_dir), dependency=[a], dependency_type="afterok")

    assert job_states(b)[f"{b}_0"] == "PENDING"
    states = wait([a, b], poll_s=1.0, timeout_s=WAIT_S)

    assert states == {f"{a}_0": "COMPLETED", f"{b}_0": "COMPLETED"}
    assert _read_float(b_dir / "start.txt") >= _read_float(a_dir / "end.txt")


def test_failing_task_is_failed_others_complete(cluster: None, job_dir: Path) -> None:
    commands = ["touch ok_0", "echo boom >&2; exit 3", "touch ok_2"]
    job = _submit_array(commands, job_dir)

    states = wait(job, poll_s=1.0, timeout_s=WAIT_S)

    assert states == {f"{job}_0": "COMPLETED", f"{job}_1": "FAILED", f"{job}_2": "COMPLETED"}
    assert (job_dir / "ok_0").exists() and (job_dir / "ok_2").exists()
    assert "boom" in (job_dir / "logs" / f"{job}_1.err").read_text()


def test_afterok_on_failed_job_is_cancelled_by_wait(cluster: None, job_dir: Path) -> None:
    a_dir, b_dir = job_dir / "a", job_dir / "b"
    a = _submit_array(["exit 3"], a_dir)
    b = submit(_render(["touch ran"], b_dir), dependency=[a])

    states = wait([a, b], poll_s=1.0, timeout_s=WAIT_S)

    assert states == {f"{a}_0": "FAILED", f"{b}_0": "CANCELLED"}
    assert not (b_dir / "ran").exists()


def test_wait_times_out_and_cancel(cluster: None, job_dir: Path) -> None:
    job = _submit_array(["sleep 60"], job_dir)
    with pytest.raises(ExecutorError, match="not finished after"):
        wait(job, poll_s=0.5, timeout_s=2.0)
    cancel(job)
    assert wait(job, poll_s=0.5, timeout_s=WAIT_S) == {f"{job}_0": "CANCELLED"}
    cancel(job)  # cancelling a finished job is harmless


def test_unknown_job_id(cluster: None) -> None:
    assert job_states(["999999999"]) == {"999999999": "UNKNOWN"}
    with pytest.raises(ExecutorError, match="does not know"):
        wait(["999999999"], poll_s=0.5, timeout_s=10)


def test_sbatch_error_carries_stderr(cluster: None, job_dir: Path) -> None:
    options = SlurmOptions(time_limit="00:01:00", partition="no_such_partition")
    script = job_dir / "bad.sbatch"
    script.write_text(render_array_script(["true"], options, job_dir / "logs", job_dir))
    with pytest.raises(ExecutorError, match="(?i)invalid partition"):
        submit(script)


# ---------------------------------------------------------------------------------------------
# rendering and validation (no cluster needed)
# ---------------------------------------------------------------------------------------------


def test_render_array_script(tmp_path: Path) -> None:
    options = SlurmOptions(
        partition="debug",
        time_limit="1-02:00:00",
        mem_per_task="2G",
        account="proj",
        cpus_per_task=2,
        ntasks=4,
        extra_sbatch_lines=("#SBATCH --qos=short",),
        job_name="wheel_sweep",
        max_parallel=2,
    )
    text = render_array_script(["echo a", "echo 'b c'"], options, tmp_path / "logs", tmp_path)
    lines = text.splitlines()
    assert lines[0] == "#!/bin/bash"
    for expected in (
        "#SBATCH --job-name=wheel_sweep",
        "#SBATCH --time=1-02:00:00",
        "#SBATCH --ntasks=4",
        "#SBATCH --cpus-per-task=2",
        "#SBATCH --partition=debug",
        "#SBATCH --account=proj",
        "#SBATCH --mem-per-cpu=1024M",
        "#SBATCH --qos=short",
        "#SBATCH --array=0-1%2",
        f"#SBATCH --output={tmp_path}/logs/%A_%a.out",
        f"#SBATCH --error={tmp_path}/logs/%A_%a.err",
        f"#SBATCH --chdir={tmp_path}",
    ):
        assert expected in lines
    # all directives come before the first command (sbatch stops reading them there)
    first_cmd = next(i for i, ln in enumerate(lines[1:], 1) if not ln.startswith("#"))
    assert not any(ln.startswith("#SBATCH") for ln in lines[first_cmd:])
    assert 'sed -n "$((SLURM_ARRAY_TASK_ID+1))p"' in text
    assert 'exec bash -c "$LINE"' in text
    assert (tmp_path / "tasks.txt").read_text() == "echo a\necho 'b c'\n"
    assert (tmp_path / "logs").is_dir()
    if shutil.which("bash"):
        subprocess.run(["bash", "-n"], input=text, text=True, check=True)


def test_render_from_task_list_file(tmp_path: Path) -> None:
    tasks = tmp_path / "my_tasks.txt"
    tasks.write_text("true\ntrue\ntrue\ntrue\n")
    text = render_array_script(tasks, SlurmOptions(), tmp_path / "logs", tmp_path / "w")
    assert "#SBATCH --array=0-3" in text.splitlines()
    assert f"TASKS={tasks}" in text
    assert not (tmp_path / "w" / "tasks.txt").exists()


def test_render_task_runs_its_line(tmp_path: Path) -> None:
    """Run the rendered script with bash as Slurm would, for task 1."""
    text = render_array_script(
        ['echo zero > r.txt', 'echo "one $((1+1))" > r.txt'], SlurmOptions(), tmp_path / "l", tmp_path
    )
    script = tmp_path / "s.sh"
    script.write_text(text)
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": "1"}
    subprocess.run(["bash", str(script)], env=env, check=True, capture_output=True)
    assert (tmp_path / "r.txt").read_text() == "one 2\n"
    env["SLURM_ARRAY_TASK_ID"] = "5"
    proc = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True)
    assert proc.returncode == 96 and "no line 6" in proc.stderr


@pytest.mark.parametrize(
    "line, message",
    [
        ("--qos=short", "must start with '#SBATCH '"),
        ("#SBATCH", "must start with '#SBATCH '"),
        ("#SBATCH    ", "must start with '#SBATCH '"),
        ("#SBATCH --qos=short\necho pwned", "newline"),
        ("#SBATCH --qos=short\r", "newline"),
    ],
)
def test_bad_extra_sbatch_line_refused(line: str, message: str) -> None:
    with pytest.raises(SlurmOptionsError, match=message):
        SlurmOptions(extra_sbatch_lines=(line,))


def test_extra_sbatch_lines_must_be_tuple() -> None:
    with pytest.raises(SlurmOptionsError, match="tuple of strings"):
        SlurmOptions(extra_sbatch_lines="#SBATCH --qos=short")  # type: ignore[arg-type]


@pytest.mark.parametrize("good", ["01:00:00", "30", "10:00", "2-00", "1-12:30", "1-12:30:00",
                                  "100:00:00"])
def test_time_limit_accepted(good: str) -> None:
    assert SlurmOptions(time_limit=good).time_limit == good


@pytest.mark.parametrize("bad", ["1h", "01:00:00 ", "01:60:00", "00:00:75", "1-25:00:00", "",
                                 "0", "00:00:00", "-1", "01:00:00\n#SBATCH --x"])
def test_time_limit_refused(bad: str) -> None:
    with pytest.raises(SlurmOptionsError, match="time_limit"):
        SlurmOptions(time_limit=bad)


@pytest.mark.parametrize("bad", ["2GB", "0", "1.5G", "-1G", "two", "2 G"])
def test_mem_refused(bad: str) -> None:
    with pytest.raises(SlurmOptionsError, match="mem_per_task"):
        SlurmOptions(mem_per_task=bad)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"cpus_per_task": 0}, "cpus_per_task"),
        ({"ntasks": True}, "ntasks"),
        ({"job_name": "two words"}, "job_name"),
        ({"partition": "debug\n#SBATCH"}, "partition"),
        ({"account": ""}, "account"),
    ],
)
def test_other_options_refused(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(SlurmOptionsError, match=message):
        SlurmOptions(**kwargs)  # type: ignore[arg-type]


def test_bad_commands_and_paths_refused(tmp_path: Path) -> None:
    opts = SlurmOptions()
    with pytest.raises(SlurmOptionsError, match="newline"):
        render_array_script(["echo a\necho b"], opts, tmp_path / "l", tmp_path)
    with pytest.raises(SlurmOptionsError, match="empty"):
        render_array_script(["  "], opts, tmp_path / "l", tmp_path)
    with pytest.raises(SlurmOptionsError, match="single string"):
        render_array_script("echo a", opts, tmp_path / "l", tmp_path)  # type: ignore[arg-type]
    with pytest.raises(SlurmOptionsError, match="at least one"):
        render_array_script([], opts, tmp_path / "l", tmp_path)
    with pytest.raises(SlurmOptionsError, match="whitespace"):
        render_array_script(["true"], opts, tmp_path / "my logs", tmp_path)


def test_submit_argument_validation(tmp_path: Path) -> None:
    script = tmp_path / "s.sbatch"
    script.write_text("#!/bin/bash\ntrue\n")
    with pytest.raises(SlurmOptionsError, match="dependency"):
        submit(script, dependency=["12;rm -rf /"])
    with pytest.raises(SlurmOptionsError, match="dependency_type"):
        submit(script, dependency=["12"], dependency_type="before")
    with pytest.raises(SlurmOptionsError, match="array"):
        submit(script, array="0-3 --wrap=x")
    with pytest.raises(ExecutorError, match="does not exist"):
        submit(tmp_path / "missing.sbatch")
