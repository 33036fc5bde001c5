<edges>
  <edge id="in" from="start" to="drop" numLanes="2" speed="20"/>
  <edge id="out" from="drop" to="end" numLanes="1" speed="20"/>
</edges>
