cmake_minimum_required(VERSION 3.8)
project(defnet_msgs)
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/DepthForecast.msg"
  DEPENDENCIES builtin_interfaces std_msgs sensor_msgs)
ament_package()
