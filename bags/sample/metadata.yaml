rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 16999947916
  starting_time:
    nanoseconds_since_epoch: 1797945325683354090
  message_count: 85
  topics_with_message_count:
    - topic_metadata:
        name: /press1/ir_camera/image
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 5
            reliability: best_effort
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
      message_count: 4
    - topic_metadata:
        name: /press1/press/events
        type: deepforge_msgs/msg/PressEvent
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 50
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_3a7e6ebc8eb31dac8a50be4a203733a8d18378c20d72e55b1a164f453e6800a0
      message_count: 11
    - topic_metadata:
        name: /press1/deepforge/surface_temperature
        type: deepforge_msgs/msg/SurfaceTemperature
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_139a5c1f5a44a8b0d002feec75a0a369631be3d427e7b40c59f8d690403fb5bd
      message_count: 3
    - topic_metadata:
        name: /press1/deepforge/fields
        type: deepforge_msgs/msg/MicrostructureField
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_a82bae528cee29d4ebea8dc9ccad26abd3782281cc462bc1eeb6aa83e5e71f9e
      message_count: 3
    - topic_metadata:
        name: /press1/press/wait_time_cmd
        type: deepforge_msgs/msg/WaitTimeCommand
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 30
              nsec: 0
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_795f6ee583141def8773f53a18813be7aebaebf4ec34a6cfb259e536ad09edeb
      message_count: 3
    - topic_metadata:
        name: /press1/plant/ground_truth/fields
        type: deepforge_msgs/msg/MicrostructureField
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_a82bae528cee29d4ebea8dc9ccad26abd3782281cc462bc1eeb6aa83e5e71f9e
      message_count: 3
    - topic_metadata:
        name: /press1/deepforge/grain_size_image
        type: sensor_msgs/msg/Image
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 3
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47
      message_count: 3
    - topic_metadata:
        name: /press1/press/die_temperature
        type: sensor_msgs/msg/Temperature
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_72514a14126ab9f8a9abec974c78e5610a367b59db5da355ff1fb982d5bad4b8
      message_count: 4
    - topic_metadata:
        name: /press1/quality/part_measurements
        type: deepforge_msgs/msg/PartMeasurement
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 50
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_8b527e108a2321a9f907841707fee53a8f8adcaeb9c733703cf6d7bee0438e60
      message_count: 1
    - topic_metadata:
        name: /press1/deepforge/grain_correction
        type: deepforge_msgs/msg/GrainCorrection
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: transient_local
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_bd1f1a309157ff82b7c739d245e0f4f7640b54261368745dc2fc2c4cc50818d4
      message_count: 3
    - topic_metadata:
        name: /diagnostics
        type: diagnostic_msgs/msg/DiagnosticArray
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 10
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e
      message_count: 40
    - topic_metadata:
        name: /clock
        type: rosgraph_msgs/msg/Clock
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 1
            reliability: best_effort
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564
      message_count: 7
  compression_format: ""
  compression_mode: ""
  relative_file_paths:
    - 20261222T131523Z-c0c5_0.mcap
  files:
    - path: 20261222T131523Z-c0c5_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1797945325683354090
      duration:
        nanoseconds: 16999947916
      message_count: 85
  custom_data:
    deepforge_ros/namespace: /press1
    deepforge_ros/run_id: 20261222T131523Z-c0c5
  ros_distro: jazzy
