<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for DeepForge nodes on different hosts (FASTRTPS_DEFAULT_PROFILES_FILE):
  UDPv4 is the only transport (no shared memory, no TCP), with 4 MiB socket buffers.

  Why the buffers: an IR frame (320x240 32FC1, 307 kB) is best effort and travels as five
  ~64 kB datagrams, each cut into ~44 IP fragments at MTU 1500. With Linux's default 208 kB
  receive buffer two or three datagrams fill it and the rest of the frame is dropped (measured
  with tests/test_two_hosts.py and the default buffers: no frame of the first cycle reached the
  soft sensor, every command was a fallback). 4 MiB holds several frames. The kernel caps
  SO_RCVBUF / SO_SNDBUF at net.core.rmem_max / wmem_max: a host must allow at least 4194304
  (sysctl; see SECURITY.md, "Deployment").

  Why UDPv4 only: between processes of one machine Fast DDS prefers shared memory; on two
  real hosts there is none, and in the two-namespace test /dev/shm is common to both, so it
  would bypass the link under test.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>deepforge_udpv4</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="deepforge_udpv4_only" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>deepforge_udpv4</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
