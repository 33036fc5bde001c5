<nodes>
  <!-- a two-lane highway (west -> east) with an on-ramp joining at "merge"; its acceleration lane ends at "acc_end" -->
  <node id="west" x="0" y="0"/>
  <node id="merge" x="800" y="0"/>
  <node id="acc_end" x="1000" y="0"/>
  <node id="east" x="1600" y="0"/>
  <node id="ramp_start" x="500" y="-40"/>
</nodes>
