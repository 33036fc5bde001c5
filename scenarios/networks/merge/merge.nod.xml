<nodes>
  <node id="start" x="0" y="0"/>
  <node id="drop" x="300" y="0"/>
  <node id="end" x="600" y="0"/>
</nodes>
