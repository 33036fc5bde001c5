<connections>
  <connection from="in" to="out" fromLane="0" toLane="0"/>
</connections>
