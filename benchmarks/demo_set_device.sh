#!/bin/bash
# The development set (benchmarks/demo_set.py) on a bare 16-core machine without a package
# index (Python 3.12 with numpy, rich and matplotlib; no MuJoCo, Pinocchio, CoACD, ruckig,
# python-can, rerun-sdk). docs/benchmarks.md ("Next runs on the GPU machine") gives the commands.
#
#   workstation:  bash benchmarks/demo_set_device.sh pack [DEMO_DIR]   # -> .bench/ (~50 MB)
#   machine:      JOBS=11 THREADS=2 bash .bench/demo_set_device.sh start
#                 (SEEDS="1 2" JOBS=4 EXTRA_ARGS="--only NAME ...": one set per seed, side by side;
#                  SETS=$'NAME ARGS\n...': one set per line with its own arguments)
#                 bash /tmp/sd/demo_set_device.sh collect SECONDS       # -> $OUT
#
# pack: cp312 manylinux wheels of the CPU run's dependencies (not mujoco-warp / warp-lang:
# the CPU backend never imports them), installed here into a --target tree, headers and
# static libraries dropped, copies of the same shared library turned into links, as .tar.xz;
# rich and matplotlib likewise in a second tree (used only where the machine lacks them);
# the committed code (git archive HEAD, never the working tree) and its commit id; the demos;
# this machine's CoACD cache (run the set here once with --retarget-args=--ik-only to fill it).
# rerun-sdk (170 MB wheel) does not travel: the set writes no recordings, and the reports'
# module imports rerun only for names, so an import-only placeholder stands in for it (any
# use raises) where the machine has no rerun.
set -euo pipefail
cmd=${1:?usage: demo_set_device.sh pack [DEMO_DIR] | start | collect SECONDS}
W=/tmp/sd

case "$cmd" in
pack)
  demos=${2:-../shared/demos}
  root=$(git rev-parse --show-toplevel)
  cd "$root"
  grep -qx "/.bench/" .git/info/exclude 2>/dev/null || { mkdir -p .git/info; echo "/.bench/" >> .git/info/exclude; }
  tmp=$(mktemp -d)
  plat=(--only-binary=:all: --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64
        --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
  python -m pip download -q "${plat[@]}" -d "$tmp/whl" "mujoco==4.0.1" "pin>=4.1,<5" "ruckig>=0.19,<0.20" \
    "python-can>=4.6,<4.7" "coacd>=1.0.14,<2" "rich>=13" "matplotlib>=3.8" "numpy>=2,<3"
  w=$tmp/whl
  python -m pip install -q --no-index --no-deps --no-compile --target "$tmp/site312" "${plat[@]}" \
    $w/mujoco-4*.whl $w/mujoco_core-*.whl $w/pin-*.whl $w/libpinocchio-*.whl $w/libcoal-*.whl $w/coal-*.whl \
    $w/eigenpy-*.whl $w/cmeel-0*.whl $w/cmeel_*.whl $w/coacd-*.whl $w/ruckig-*.whl $w/python_can-*.whl
  python -m pip install -q --no-index --no-deps --no-compile --target "$tmp/sitex" "${plat[@]}" \
    $w/rich-*.whl $w/pygments-*.whl $w/markdown_it_py-*.whl $w/mdurl-*.whl $w/matplotlib-*.whl \
    $w/contourpy-*.whl $w/cycler-*.whl $w/fonttools-*.whl $w/kiwisolver-*.whl $w/pyparsing-*.whl \
    $w/python_dateutil-*.whl $w/pillow-*.whl $w/packaging-*.whl $w/tzdata-*.whl
  s=$tmp/site312
  rm -rf "$s/bin" "$s/include" "$s/cmeel.prefix/include" "$s/cmeel.prefix/share" "$s/cmeel.prefix/bin" \
    "$s/cmeel.prefix/lib/cmake" "$s/cmeel.prefix/lib64/cmake" "$tmp/sitex/bin"
  find "$s" -name "*.a" -delete
  python - "$s" <<'EOF'
import collections, hashlib, os, sys
groups = collections.defaultdict(list)
for root, _, files in os.walk(sys.argv[1]):
    for f in files:
        p = os.path.join(root, f)
        if ".so" in f and not os.path.islink(p):
            groups[(root, hashlib.sha1(open(p, "rb").read()).hexdigest())].append(p)
for ps in groups.values():
    keep = max(ps, key=len)  # libX.so.1.2.3: the others become links to it
    for p in ps:
        if p != keep:
            os.remove(p)
            os.symlink(os.path.basename(keep), p)
EOF
  rm -rf .bench && mkdir -p .bench/demos .bench/shim/rerun/blueprint
  tar cJf .bench/site312.tar.xz -C "$tmp" site312
  tar cJf .bench/sitex.tar.xz -C "$tmp" sitex
  cat > .bench/shim/rerun/__init__.py <<'EOF'
"""Import-only placeholder for rerun-sdk where it is not installed (the set writes no recordings)."""


def __getattr__(name):
    raise AttributeError(f"rerun.{name}: rerun-sdk is not installed on this machine (import-only placeholder)")
EOF
  cp .bench/shim/rerun/__init__.py .bench/shim/rerun/blueprint/__init__.py
  git archive HEAD -o .bench/code.tar
  git rev-parse HEAD > .bench/COMMIT
  cp "$demos"/*.npz .bench/demos/
  # CoACD decompositions made here (keyed by mesh and parameters): minutes per object saved there
  cache=${SPIDER_DEPLOY_CACHE:-$HOME/.cache/spider-deploy}
  if [ -d "$cache/convex" ]; then mkdir -p .bench/cache && cp -r "$cache/convex" .bench/cache/; fi
  cp benchmarks/demo_set_device.sh .bench/
  rm -rf "$tmp"
  du -sh .bench
  ;;
start)
  B=$(cd "$(dirname "$0")" && pwd)
  mkdir -p $W/code $W/out $W/cache
  tar xJf $B/site312.tar.xz -C /tmp
  tar xf $B/code.tar -C $W/code
  cp $B/COMMIT $B/demo_set_device.sh $W/
  # the demos too: a later call without carry removes the carried folder while the set runs
  # (on 2026-12-24 the two demos that started during the second call failed: "no such file")
  rm -rf $W/demos && cp -r $B/demos $W/demos
  if [ -d $B/cache/convex ]; then cp -r $B/cache/convex $W/cache/; fi
  PP=$W/code:/tmp/site312:/tmp/site312/cmeel.prefix/lib/python3.12/site-packages
  if ! python3 -c "import rich, matplotlib" 2>/dev/null; then
    tar xJf $B/sitex.tar.xz -C /tmp && PP=$PP:/tmp/sitex && echo "rich/matplotlib: carried"
  fi
  # the placeholder is copied out of the carried folder: a later call without carry removes that
  # folder while the set still runs (on 2026-12-24 the dry-runs that started during the second
  # call failed on "No module named 'rerun'")
  if ! python3 -c "import rerun" 2>/dev/null; then
    rm -rf $W/shim && cp -r $B/shim $W/shim && PP=$PP:$W/shim && echo "rerun: import-only placeholder"
  fi
  echo "export PYTHONPATH=$PP MPLBACKEND=Agg SPIDER_DEPLOY_CACHE=$W/cache PYTHONUNBUFFERED=1" > $W/env.sh
  . $W/env.sh
  echo "cores $(nproc); $(grep -m1 'model name' /proc/cpuinfo); $(python3 --version)"
  python3 -c "import numpy, mujoco, pinocchio, coacd, ruckig, can, rich, matplotlib
print('numpy', numpy.__version__, 'mujoco', mujoco.__version__, 'pinocchio', pinocchio.__version__)"
  cd $W/code
  python3 -m spider_deploy.cli retarget --help > /dev/null
  # a new process session: the set runs on between calls while the machine is held
  # SEEDS="1 2": one set per optimizer seed, side by side (JOBS each), into $W/out/seedS;
  # SETS: one line per set, "NAME ARGS" (its own arguments of demo_set.py), into $W/out/NAME,
  # e.g. SETS=$'seed1 --seed 1\nref0 --seed 0 --retarget-args="--set optimizer_overrides.X=true"'
  if [ -n "${SETS:-}" ] || [ -n "${SEEDS:-}" ]; then
    sets=${SETS:-$(for s in $SEEDS; do echo "seed$s --seed $s"; done)}
    {
      while read -r name args; do
        [ -n "$name" ] || continue
        echo "python3 benchmarks/demo_set.py $W/demos --out $W/out/$name $args --jobs ${JOBS:-4}" \
          "--threads ${THREADS:-2} --commit $(cat $B/COMMIT) --cli 'python3 -m spider_deploy.cli' --quiet" \
          "${EXTRA_ARGS:-} > $W/set-$name.log 2>&1 &"
      done <<< "$sets"
      echo wait
    } > $W/seeds.sh
    setsid nohup bash $W/seeds.sh > $W/set.log 2>&1 < /dev/null &
  else
    setsid nohup python3 benchmarks/demo_set.py $W/demos --default --out $W/out --jobs "${JOBS:-8}" \
      --threads "${THREADS:-2}" --commit "$(cat $B/COMMIT)" --cli "python3 -m spider_deploy.cli" --quiet \
      ${EXTRA_ARGS:-} > $W/set.log 2>&1 < /dev/null &
  fi
  echo $! > $W/set.pid
  echo "set started, pid $(cat $W/set.pid), $(date -u +%T)"
  ;;
collect)
  : "${OUT:?OUT must name the folder that comes back}"
  limit=${2:-500}
  t0=$(date +%s)
  while kill -0 "$(cat $W/set.pid)" 2>/dev/null && [ $(( $(date +%s) - t0 )) -lt "$limit" ]; do sleep 10; done
  if kill -0 "$(cat $W/set.pid)" 2>/dev/null; then echo "still running, $(date -u +%T)"; else echo "set finished, $(date -u +%T)"; fi
  cp $W/set*.log $OUT/
  cd $W/out
  echo "results: $(find . -name '*.json' ! -name summary.json -maxdepth 2 | wc -l)"
  tar cJf $OUT/results.tar.xz --exclude='*.npz' --exclude='*.png' .
  eps=$(ls */episode.npz */*/episode.npz 2>/dev/null || true)
  figs=$(ls */*.png */*/*.png 2>/dev/null || true)
  if [ -n "$eps" ]; then tar cf $OUT/episodes.tar $eps; fi
  if [ -n "$figs" ]; then tar cf $OUT/figures.tar $figs; fi
  ls -la $OUT
  uptime
  tail -20 $W/set.log
  ;;
*)
  echo "unknown command $cmd" >&2
  exit 2
  ;;
esac
