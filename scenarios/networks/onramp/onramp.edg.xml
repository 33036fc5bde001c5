<edges>
  <edge id="up" from="west" to="merge" numLanes="2" speed="30"/>
  <edge id="ramp" from="ramp_start" to="merge" numLanes="1" speed="20"/>
  <!-- lane 0 is the ramp's acceleration lane (200 m), lanes 1-2 the highway's -->
  <edge id="acc" from="merge" to="acc_end" numLanes="3" speed="30"/>
  <edge id="down" from="acc_end" to="east" numLanes="2" speed="30"/>
</edges>
