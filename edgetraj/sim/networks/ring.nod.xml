<nodes>
    <node id="S0a" x="45" y="0" type="priority"/>
    <node id="SZ" x="70" y="0" type="priority"/>
    <node id="SJ" x="150" y="0" type="priority"/>
    <node id="S1a" x="195" y="0" type="priority"/>
    <node id="N0a" x="195" y="120" type="priority"/>
    <node id="NZ" x="170" y="120" type="priority"/>
    <node id="NJ" x="80" y="120" type="priority"/>
    <node id="N1a" x="45" y="120" type="priority"/>
    <node id="SD" x="150" y="-50" type="dead_end"/>
    <node id="ND" x="80" y="170" type="dead_end"/>
</nodes>
