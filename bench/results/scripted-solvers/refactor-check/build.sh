#!/usr/bin/env bash
# The check that the plug-in refactor changed no episode: dump.cpp built against the adapter before the refactor
# (examples/dart/tasks.{hpp,cpp} of commit cfd398f, copied to /tmp/old) and against the new one, run, diffed.
# Needs build/tasks configured with -DCMAKE_EXPORT_COMPILE_COMMANDS=ON and its pprl_dart target built.
set -euo pipefail
cd "$(dirname "$0")/../../../.."
mkdir -p /tmp/old /tmp/golden
git show cfd398f:examples/dart/tasks.cpp > /tmp/old/tasks.cpp
git show cfd398f:examples/dart/tasks.hpp > /tmp/old/tasks.hpp
cp bench/results/scripted-solvers/refactor-check/dump.cpp /tmp/golden/
B=build/tasks
cmd=$(python3 -c "
import json
for e in json.load(open('$B/compile_commands.json')):
    if e['file'].endswith('examples/dart/tasks.cpp'):
        print(e['command']); break
")
flags=$(echo "$cmd" | sed -e 's/^[^ ]* //' -e 's/ -o [^ ]*//' -e 's/ -c [^ ]*//')
cxx=$(echo "$cmd" | awk '{print $1}')
$cxx $flags -I/tmp/old -c /tmp/old/tasks.cpp -o /tmp/golden/old_tasks.o
$cxx -I/tmp/old $flags -c /tmp/golden/dump.cpp -o /tmp/golden/dump_old.o
$cxx $flags -Iexamples/dart -c /tmp/golden/dump.cpp -o /tmp/golden/dump_new.o
cd $B/examples/dart
libs=$(sed -e 's/.*libpprl_dart.a//' CMakeFiles/test_dart.dir/link.txt)
o=CMakeFiles/pprl_dart.dir
$cxx -O3 /tmp/golden/dump_old.o /tmp/golden/old_tasks.o $o/camera.cpp.o $o/meshes.cpp.o $o/robot.cpp.o -o /tmp/golden/dump_old $libs
$cxx -O3 /tmp/golden/dump_new.o libpprl_dart.a -o /tmp/golden/dump_new $libs
/tmp/golden/dump_old > /tmp/golden/old.txt
/tmp/golden/dump_new > /tmp/golden/new.txt
diff /tmp/golden/old.txt /tmp/golden/new.txt && echo "identical: $(wc -l < /tmp/golden/old.txt) lines"
