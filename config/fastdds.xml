<?xml version="1.0" encoding="UTF-8"?>
<!-- a2si's Fast DDS profile: large shared-memory segments so 640x480 images and 100k-point
     clouds are not dropped, plus UDPv4 restricted to loopback. Builtin transports are off so
     nothing ever leaves 127.0.0.1. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>a2si_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>a2si_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="a2si_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>a2si_shm</transport_id>
        <transport_id>a2si_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
