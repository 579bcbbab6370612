"""Check skygraph's run.mcap logs with two readers that are not ours.

1. The TypeScript @mcap/core reader (node): the file record by record with every
   CRC checked (McapStreamReader), then through its summary (McapIndexedReader),
   every message decoded with the schema embedded in the file (protobufjs from the
   FileDescriptorSet; JSON channels parsed and, with ajv, validated against their
   embedded JSON Schema); log time = publish time = every in-message timestamp,
   log-time order, per-channel counts equal to the summary's statistics, and every
   frame_id of a 3D message connected to the `site` root through /tf and /tf_static.
2. Rerun's `rerun mcap convert` (no warning or error about the file), `rerun mcap
   check --full` (no timeline issue), `rerun rrd verify` of the converted file and,
   from `rerun rrd print`, one row per message on every topic (one per transform on
   /tf and /tf_static).

Beside the checks the JSON records what the map scenes show (`scenes`: per
/map/* topic the updates, entities and uncertainty ellipses with the range of
their 1-sigma semi-axes), read with skygraph's own reader.

The tools are not project dependencies: point at them with --mcap-core (a
node_modules directory holding @mcap/core, protobufjs, @foxglove/wasm-zstd and,
optionally, ajv) and --rerun (the rerun executable, e.g. of `pip install
rerun-sdk` in a venv of its own). A missing tool is skipped with a message.
Rerun runs with its usage analytics off (a config of its own in a temporary
XDG directory), so it sends nothing.

    scripts/check_logs.py --mcap-core /tmp/mcapcheck/node_modules --rerun /tmp/rerunvenv/bin/rerun \\
        --generate /tmp/logs --json results/log_checks.json

--generate DIR first writes fresh logs there with the installed skygraph: a small
simulated parking flight parked with scale and smoother, and a demo (simulated
paving flight tracked with every method). Other arguments: run.mcap files or
directories searched for *.mcap. Exit status 1 when a check finds a problem.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

JS_CHECKER = r"""
const fs = require("fs");
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");
const zstd = require("@foxglove/wasm-zstd");
let Ajv2020 = null;
try { Ajv2020 = require("ajv/dist/2020"); } catch (e) { Ajv2020 = null; }

const IMAGE_ONLY = new Set(["foxglove.CompressedImage", "foxglove.RawImage", "foxglove.CameraCalibration",
                            "foxglove.LocationFix"]);

function walk(obj, visit, key) {
  if (obj && typeof obj === "object") {
    visit(key, obj);
    for (const [k, v] of Object.entries(obj)) walk(v, visit, k);
  }
}

async function check(path) {
  await zstd.isLoaded;
  const problems = [];
  const buf = fs.readFileSync(path);
  const decompressHandlers = { zstd: (data, size) => zstd.decompress(data, Number(size)) };

  // 1. every record in file order, CRCs checked
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(buf);
  const records = {};
  let streamMessages = 0;
  for (let r; (r = stream.nextRecord()); ) {
    records[r.type] = (records[r.type] ?? 0) + 1;
    if (r.type === "Message") streamMessages++;
  }
  if (!stream.done()) problems.push("stream reader: the file is not a complete MCAP");

  // 2. through the summary, every message decoded with the embedded schemas
  const readable = { size: async () => BigInt(buf.length),
                     read: async (offset, length) => buf.subarray(Number(offset), Number(offset + length)) };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  const types = new Map(), validators = new Map();
  const ajv = Ajv2020 ? new Ajv2020({ strict: false, allErrors: true }) : null;
  for (const [id, schema] of reader.schemasById) {
    if (schema.encoding === "protobuf") {
      const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
      types.set(id, root.lookupType(schema.name));
    } else if (schema.encoding === "jsonschema" && ajv) {
      validators.set(id, ajv.compile(JSON.parse(new TextDecoder().decode(schema.data))));
    } else if (schema.encoding !== "jsonschema") {
      problems.push(`schema ${schema.name}: unexpected encoding ${schema.encoding}`);
    }
  }
  const counts = {}, frameUses = new Map(), tfEdges = [];
  let decoded = 0, stamps = 0, jsonValidated = 0, transforms = 0, lastLog = -1n;
  const stampProblems = new Map();
  for await (const msg of reader.readMessages()) {
    const channel = reader.channelsById.get(msg.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    let object;
    try {
      if (channel.messageEncoding === "protobuf") {
        const type = types.get(channel.schemaId);
        object = type.toObject(type.decode(msg.data), { longs: String, defaults: true });
      } else if (channel.messageEncoding === "json") {
        object = JSON.parse(new TextDecoder().decode(msg.data));
        const validate = validators.get(channel.schemaId);
        if (validate) {
          jsonValidated++;
          if (!validate(object)) problems.push(`${channel.topic}: not valid under its JSON Schema: ` +
                                               JSON.stringify(validate.errors.slice(0, 3)));
        }
      } else {
        problems.push(`${channel.topic}: unexpected message encoding ${channel.messageEncoding}`);
        continue;
      }
    } catch (e) {
      problems.push(`${channel.topic}: does not decode with its schema: ${e.message}`);
      continue;
    }
    decoded++;
    counts[channel.topic] = (counts[channel.topic] ?? 0) + 1;
    if (msg.logTime !== msg.publishTime) problems.push(`${channel.topic}: publish time != log time`);
    if (msg.logTime < lastLog) problems.push(`${channel.topic}: message out of log-time order`);
    lastLog = msg.logTime;
    walk(object, (key, value) => {
      if (key === "timestamp") {
        const sec = BigInt(value.seconds ?? value.sec ?? 0), nsec = BigInt(value.nanos ?? value.nsec ?? 0);
        stamps++;
        if (sec * 1000000000n + nsec !== msg.logTime) stampProblems.set(channel.topic, (stampProblems.get(channel.topic) ?? 0) + 1);
      }
      if (typeof value.frame_id === "string" && schema && !IMAGE_ONLY.has(schema.name)) {
        frameUses.set(value.frame_id, (frameUses.get(value.frame_id) ?? new Set()).add(channel.topic));
      }
    });
    if (schema && schema.name === "foxglove.FrameTransforms") {
      for (const t of object.transforms) {
        transforms++;
        tfEdges.push([t.parent_frame_id, t.child_frame_id]);
        if (!t.translation || !t.rotation) problems.push(`${channel.topic}: transform without translation or rotation`);
      }
    }
  }
  for (const [topic, n] of stampProblems) problems.push(`${topic}: ${n} in-message timestamps differ from the log time`);

  // 3. counts against the summary and the stream
  const stats = reader.statistics;
  const statsCounts = {};
  for (const [id, n] of stats?.channelMessageCounts ?? []) statsCounts[reader.channelsById.get(id).topic] = Number(n);
  for (const topic of new Set([...Object.keys(counts), ...Object.keys(statsCounts)])) {
    if ((counts[topic] ?? 0) !== (statsCounts[topic] ?? 0))
      problems.push(`${topic}: ${counts[topic] ?? 0} messages read, the statistics say ${statsCounts[topic] ?? 0}`);
  }
  if (streamMessages !== decoded) problems.push(`${streamMessages} messages in the file, ${decoded} decoded through the index`);
  if (!stats || Number(stats.messageCount) !== decoded) problems.push("statistics record missing or its message count differs");

  // 4. frames: everything drawn in 3D hangs off `site`
  const tree = new Set(["site"]);
  for (let grew = true; grew; ) {
    grew = false;
    for (const [parent, child] of tfEdges) if (tree.has(parent) && !tree.has(child)) { tree.add(child); grew = true; }
  }
  for (const [frame, topics] of frameUses) {
    if (!frame) problems.push(`${[...topics].join(", ")}: empty frame_id`);
    else if (!tree.has(frame)) problems.push(`frame ${frame} (${[...topics].join(", ")}) is not connected to site`);
  }

  const attachments = [], metadata = [];
  for await (const a of reader.readAttachments()) attachments.push(a.name);
  for await (const m of reader.readMetadata()) metadata.push(m.name);
  return { path, bytes: buf.length, records, messages: decoded, topics: counts, in_message_timestamps: stamps,
           json_validated: jsonValidated, json_schema_validator: ajv ? "ajv" : null, transforms,
           frames: [...tree].sort(), attachments, metadata, problems };
}

(async () => {
  const out = [];
  for (const path of process.argv.slice(2)) {
    try { out.push(await check(path)); }
    catch (e) { out.push({ path, problems: [`reader failed: ${e.message}`] }); }
  }
  console.log(JSON.stringify(out));
})();
"""

ANALYTICS_OFF = {"analytics_enabled": False, "analytics_id": "0" * 32, "metadata": {}}
ROW_LINE = re.compile(r"^Chunk\(\S+\) with (\d+) rows \([^)]*\) - (\S+) - data columns: \[(.*)\]$")
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def node_versions(modules: Path) -> dict[str, str]:
    versions = {"node": subprocess.run(["node", "--version"], capture_output=True, text=True).stdout.strip()}
    for package in ("@mcap/core", "protobufjs", "@foxglove/wasm-zstd", "ajv"):
        manifest = modules / package / "package.json"
        if manifest.is_file():
            versions[package] = json.loads(manifest.read_text())["version"]
    return versions


def check_with_mcap_core(modules: Path, logs: list[Path]) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "check.js"
        script.write_text(JS_CHECKER)
        env = {**os.environ, "NODE_PATH": str(modules)}
        result = subprocess.run(["node", str(script), *map(str, logs)], capture_output=True, text=True, env=env,
                                timeout=600)
    if result.returncode != 0 or not result.stdout.strip():
        raise SystemExit(f"check_logs: the @mcap/core checker failed: {result.stderr.strip()[-2000:]}")
    return json.loads(result.stdout)


def expected_rows(log: Path) -> dict[str, int]:
    """Rows Rerun should make per topic: one per message, one per transform of a FrameTransforms."""
    from skygraph.logs.replay import iter_decoded

    rows: Counter[str] = Counter()
    for m in iter_decoded(log):
        rows[m.topic] += len(m.message.transforms) if m.schema == "foxglove.FrameTransforms" else 1
    return dict(rows)


def check_with_rerun(rerun: str, log: Path, work: Path, env: dict) -> dict:
    problems: list[str] = []
    rrd = work / (log.parent.name + ".rrd")

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([rerun, *args], capture_output=True, text=True, env=env, timeout=600)

    convert = run("mcap", "convert", str(log), "--application-id", "skygraph", "-o", str(rrd))
    noisy = [ANSI.sub("", line) for line in convert.stderr.splitlines() if re.search(r"\b(WARN|ERROR)\b", line)]
    if convert.returncode != 0:
        problems.append(f"mcap convert exited {convert.returncode}")
    problems += [f"mcap convert: {line.strip()}" for line in noisy]
    check = run("mcap", "check", "--full", str(log))
    statuses = [line.split() for line in ANSI.sub("", check.stdout).splitlines()
                if re.match(r"^\s*\S+\s+\d+\s+\d+\s+/", line)]
    problems += [f"mcap check: {' '.join(s)}" for s in statuses if s[0] != "ok"]
    if check.returncode != 0:
        problems.append(f"mcap check exited {check.returncode}: {check.stderr.strip()[-500:]}")
    verify = run("rrd", "verify", str(rrd)) if rrd.is_file() else None
    if verify is None or verify.returncode != 0:
        problems.append(f"rrd verify failed: {'' if verify is None else verify.stderr.strip()[-500:]}")
    printed = run("rrd", "print", str(rrd)) if rrd.is_file() else None
    rows: Counter[str] = Counter()
    archetypes: dict[str, set[str]] = {}
    for line in ([] if printed is None else ANSI.sub("", printed.stdout).splitlines()):
        match = ROW_LINE.match(line.strip())
        if not match or match.group(2).startswith("/__mcap") or "McapChannel:" in match.group(3):
            continue
        rows[match.group(2)] += int(match.group(1))
        archetypes.setdefault(match.group(2), set()).update(c.split(":")[0] for c in match.group(3).split())
    expected = expected_rows(log)
    for topic in sorted(set(expected) | set(rows)):
        if rows.get(topic, 0) != expected.get(topic, 0):
            problems.append(f"{topic}: {rows.get(topic, 0)} rows in the .rrd, expected {expected.get(topic, 0)}")
    return {"path": str(log), "rows": dict(rows), "archetypes": {t: sorted(a) for t, a in sorted(archetypes.items())},
            "check_topics": len(statuses), "problems": problems}


def scene_contents(log: Path) -> dict[str, dict]:
    """What the map scenes show (read with skygraph's reader, for the record beside the
    checks): per SceneUpdate topic the updates, entities of the last one, the uncertainty
    ellipses it draws (feature markers: 1 and 2 sigma of the smoother's estimate; spots:
    1 sigma per corner) and the range of their 1-sigma semi-axes, metres."""
    import json as _json

    from skygraph.logs.replay import iter_decoded

    scenes: dict[str, dict] = {}
    last: dict[str, object] = {}
    for m in iter_decoded(log):
        if m.schema == "foxglove.SceneUpdate" and m.topic.startswith("/map/"):
            scenes.setdefault(m.topic, {"updates": 0})["updates"] += 1
            last[m.topic] = m.message
    for topic, message in last.items():
        axes: list[float] = []
        for entity in message.entities:
            metadata = {item.key: item.value for item in entity.metadata}
            if "sigma_major_m" in metadata:
                axes += [float(metadata["sigma_major_m"]), float(metadata["sigma_minor_m"])]
            for major, minor, _ in _json.loads(metadata.get("ellipses", "{}")).values():
                axes += [major, minor]
        # One (major, minor) pair per estimate: a marker's (drawn at 1 and 2 sigma) or a spot corner's.
        scenes[topic].update({"entities": len(message.entities), "estimated_ellipses": len(axes) // 2,
                              "sigma_m": [round(min(axes), 5), round(max(axes), 5)] if axes else None})
    return scenes


GENERATED = ("skygraph simulate parking --width 960 --frames 12, parked with --method scale and smoother; "
             "skygraph demo --frames 20 --width 960 (a simulated paving flight tracked with every method)")


def generate(out: Path) -> list[Path]:
    """Fresh park and demo logs in `out` from the installed skygraph."""
    def cli(*args: str) -> None:
        result = subprocess.run([sys.executable, "-m", "skygraph", *args], capture_output=True, text=True)
        if result.returncode != 0:
            raise SystemExit(f"check_logs: skygraph {' '.join(args)} failed: {result.stderr.strip()[-2000:]}")

    flight = out / "parking_flight"
    cli("simulate", "parking", "--out", str(flight), "--width", "960", "--frames", "12")
    for method in ("scale", "smoother"):
        cli("park", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--vehicle",
            str(flight / "vehicle.yaml"), "--method", method, "--out", str(out / f"park_{method}"))
    cli("demo", "--out", str(out / "demo"), "--frames", "20", "--width", "960")
    return sorted(out.rglob("*.mcap"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("logs", nargs="*", type=Path, help="run.mcap files, or directories searched for *.mcap")
    parser.add_argument("--mcap-core", type=Path, help="node_modules with @mcap/core, protobufjs, @foxglove/wasm-zstd")
    parser.add_argument("--rerun", help="the rerun executable (default: rerun on PATH)")
    parser.add_argument("--generate", type=Path, metavar="DIR", help="write fresh park and demo logs into DIR first")
    parser.add_argument("--json", type=Path, help="write the outcome here (e.g. results/log_checks.json)")
    parser.add_argument("--note", action="append", default=[], help="a line on where the logs came from, kept in "
                        "the JSON (repeatable)")
    args = parser.parse_args(argv)

    logs = generate(args.generate) if args.generate else []
    for path in args.logs:
        logs += sorted(path.rglob("*.mcap")) if path.is_dir() else [path]
    if not logs:
        parser.error("no logs to check (give run.mcap files or directories, or --generate DIR)")
    record: dict = {"files": [str(p) for p in logs], "tools": {}, "mcap_core": None, "rerun": None}
    if args.generate:
        record["generated"] = {"dir": str(args.generate), "how": GENERATED}
    if args.note:
        record["notes"] = args.note
    problems = 0

    modules = args.mcap_core
    if modules is None or not (modules / "@mcap" / "core").is_dir() or shutil.which("node") is None:
        print(f"skipped the @mcap/core check: no node, or no @mcap/core in {modules} (give --mcap-core "
              "NODE_MODULES; npm install @mcap/core protobufjs @foxglove/wasm-zstd ajv in a directory of its own)")
    else:
        record["tools"].update(node_versions(modules))
        results = check_with_mcap_core(modules, logs)
        record["mcap_core"] = results
        for r in results:
            problems += len(r["problems"])
            print(f"@mcap/core {r['path']}: {r.get('messages', 0)} messages decoded, "
                  f"{r.get('in_message_timestamps', 0)} timestamps, {r.get('json_validated', 0)} JSON validated, "
                  f"{len(r['problems'])} problems")
            for p in r["problems"]:
                print(f"    {p}")

    rerun = args.rerun or shutil.which("rerun")
    if rerun is None or shutil.which(rerun) is None:
        print(f"skipped the Rerun check: no rerun executable ({args.rerun or 'not on PATH'}; give --rerun, "
              "e.g. of `pip install rerun-sdk` in a venv of its own)")
    else:
        with tempfile.TemporaryDirectory() as tmp:
            config = Path(tmp) / "config" / "rerun"
            config.mkdir(parents=True)
            (config / "analytics.json").write_text(json.dumps({
                **ANALYTICS_OFF, "config_file_path": str(config / "analytics.json"),
                "data_dir_path": str(Path(tmp) / "data" / "rerun" / "analytics")}))
            env = {**os.environ, "XDG_CONFIG_HOME": str(Path(tmp) / "config"),
                   "XDG_DATA_HOME": str(Path(tmp) / "data"), "RUST_LOG": "warn"}
            version = subprocess.run([rerun, "--version"], capture_output=True, text=True, env=env).stdout
            record["tools"]["rerun"] = version.splitlines()[0].strip() if version else "unknown"
            results = [check_with_rerun(rerun, log, Path(tmp), env) for log in logs]
        record["rerun"] = results
        for r in results:
            problems += len(r["problems"])
            print(f"rerun {r['path']}: {sum(r['rows'].values())} rows on {len(r['rows'])} entities, "
                  f"{r['check_topics']} topics checked, {len(r['problems'])} problems")
            for p in r["problems"]:
                print(f"    {p}")

    record["scenes"] = {str(log): scene_contents(log) for log in logs}
    record["problems"] = problems
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    record["skygraph_commit"] = commit.strip() or None
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=1) + "\n")
    if record["mcap_core"] is None and record["rerun"] is None:
        print(f"{len(logs)} logs, no check ran (neither tool was found)")
    else:
        print(f"{len(logs)} logs checked, {problems} problems")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
