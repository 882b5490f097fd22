<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS (rmw_fastrtps_cpp) profile for raw 640x360 images and larger on one host.

  The default shared-memory segment of a participant is 512 KiB. A raw bgr8 frame at
  640x360 is 675 KiB, so while a viewer holds its fragments the segment fills, and every
  other sample of that participant (the /pedestrians/intent clouds too) is dropped and
  resent by the reliable protocol later: planners see stalls of up to a second.
  A 16 MiB segment holds a couple of dozen such frames.

  Use: export FASTRTPS_DEFAULT_PROFILES_FILE=<this file> before starting detector_node
  (and the camera driver, when it publishes raw images).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>pedmtl_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>pedmtl_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="pedmtl_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>pedmtl_shm</transport_id>
        <transport_id>pedmtl_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
