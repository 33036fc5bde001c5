<connections>
  <connection from="up" to="acc" fromLane="0" toLane="1"/>
  <connection from="up" to="acc" fromLane="1" toLane="2"/>
  <connection from="ramp" to="acc" fromLane="0" toLane="0"/>
  <!-- the acceleration lane has no continuation: a ramp driver changes left within its 200 m -->
  <connection from="acc" to="down" fromLane="1" toLane="0"/>
  <connection from="acc" to="down" fromLane="2" toLane="1"/>
</connections>
