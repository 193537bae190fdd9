rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 19832187909
  files:
  - duration:
      nanoseconds: 19832187909
    message_count: 16191
    path: fruit_0001.mcap
    starting_time:
      nanoseconds_since_epoch: 1767258682464448110
  message_count: 16191
  relative_file_paths:
  - fruit_0001.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1767258682464448110
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1
    topic_metadata:
      name: /gopro/camera_info
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CameraInfo
      type_description_hash: 
        RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275
  - message_count: 1188
    topic_metadata:
      name: /dexvitac/tactile
      offered_qos_profiles: []
      serialization_format: cdr
      type: dexvitac_msgs/msg/TactileArray
      type_description_hash: 
        RIHS01_5cd0c4c89ab2788ade315f71bdf2fa1d7616f7eed3648e8a3572859decba94b1
  - message_count: 3953
    topic_metadata:
      name: /camera/odom/sample/time_reference
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/TimeReference
      type_description_hash: 
        RIHS01_dd66e84cf40bbb5d5a40472e6ecf2675a031334d4c426abdb2ad41801a8efc99
  - message_count: 3953
    topic_metadata:
      name: /camera/odom/sample
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 2363
    topic_metadata:
      name: /manus_glove_0/time_reference
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/TimeReference
      type_description_hash: 
        RIHS01_dd66e84cf40bbb5d5a40472e6ecf2675a031334d4c426abdb2ad41801a8efc99
  - message_count: 2363
    topic_metadata:
      name: /manus_glove_0
      offered_qos_profiles: []
      serialization_format: cdr
      type: manus_ros2_msgs/msg/ManusGlove
      type_description_hash: 
        RIHS01_4a88e5e162aeb02986986a69b4d3c017a323ab7c6ef39b34e4f1a351151482d7
  - message_count: 1185
    topic_metadata:
      name: /gopro/image_raw/compressed/time_reference
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/TimeReference
      type_description_hash: 
        RIHS01_dd66e84cf40bbb5d5a40472e6ecf2675a031334d4c426abdb2ad41801a8efc99
  - message_count: 1185
    topic_metadata:
      name: /gopro/image_raw/compressed
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/CompressedImage
      type_description_hash: 
        RIHS01_15640771531571185e2efc8a100baf923961a4d15d5569652e6cb6691e8e371a
  version: 9
