// The registry of the DART tasks: name -> factory, in the order of their ids (the first three are the Task
// enum's reach, push, open_drawer). To add a task: write tasks/<id>.cpp (a type satisfying DartTask, ending with
// PPRL_DART_TASK(<id>, <Type>); CMake picks up every file under tasks/) and add one X(<id>) line below.
#include <set>

#include "task_api.hpp"

#define PPRL_DART_TASKS(X) \
  X(reach)                 \
  X(push)                  \
  X(open_drawer)           \
  X(reach_wam)             \
  X(push_behind)           \
  X(push_over)

namespace pprl::dart_env {

#define PPRL_DART_DECLARE(ID) TaskEntry registered_task_##ID();
PPRL_DART_TASKS(PPRL_DART_DECLARE)
#undef PPRL_DART_DECLARE

const std::vector<TaskEntry>& task_entries() {
  static const std::vector<TaskEntry> entries = [] {
#define PPRL_DART_ENTRY(ID) registered_task_##ID(),
    std::vector<TaskEntry> v{PPRL_DART_TASKS(PPRL_DART_ENTRY)};
#undef PPRL_DART_ENTRY
    // the Task enum's names, and no name or alias twice
    const char* fixed[] = {"reach", "push", "open_drawer"};
    for (std::size_t i = 0; i < 3; ++i)
      require(v.size() > i && v[i].info.name == fixed[i], "task registry: entry ", i, " must be '", fixed[i], "'");
    std::set<std::string> seen;
    for (const auto& e : v) {
      require(seen.insert(e.info.name).second, "task registry: the name '", e.info.name, "' is registered twice");
      for (const auto& a : e.info.aliases)
        require(seen.insert(a).second, "task registry: the alias '", a, "' is registered twice");
    }
    return v;
  }();
  return entries;
}

}  // namespace pprl::dart_env
