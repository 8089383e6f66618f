<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS with 4 MiB UDP socket buffers (what net.core.rmem_max allows
     without privileges): RustDDS sends an image as 1 KiB fragments in one
     burst, which overflows the default 208 KiB receive buffer. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udp_big_buffers</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="mdqn_big_buffers" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>udp_big_buffers</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
