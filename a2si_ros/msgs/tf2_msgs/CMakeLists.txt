# tf2_msgs/msg/TFMessage built with the rosidl generators from PyPI (./run setup; see
# ../shared/notes/tf2-msgs-from-pip.md). Install prefix: the venv itself, whose start-up hook
# already puts $VENV/lib on LD_LIBRARY_PATH, so nothing needs setting at run time.
cmake_minimum_required(VERSION 3.22)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

# The wheels' exported CMake targets name include folders of the machine that built them
# (/opt/python/cp3XX-.../include/pythonX.Y); CMake refuses non-existent interface include
# folders, so drop those entries from every imported target (nothing installed is edited).
function(a2si_drop_missing_includes)
  get_property(targets DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(target IN LISTS targets)
    get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
    if(dirs)
      set(kept "")
      foreach(dir IN LISTS dirs)
        if(dir MATCHES "^\\$<" OR EXISTS "${dir}")
          list(APPEND kept "${dir}")
        endif()
      endforeach()
      set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${kept}")
    endif()
  endforeach()
endfunction()
a2si_drop_missing_includes()

rosidl_generate_interfaces(${PROJECT_NAME} "msg/TFMessage.msg" DEPENDENCIES geometry_msgs)
a2si_drop_missing_includes()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
