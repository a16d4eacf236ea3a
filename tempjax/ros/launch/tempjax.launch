<launch>
  <!-- The temporal map preprocessor (node: preprocessor, a drop-in for stroll_bearnav's
       map_preprocessor) or the standalone navigator (node: navigator).
       roslaunch tempjax tempjax.launch folder:=MAPS prefix:=ROUTE stc_file:=HISTORY.txt -->
  <arg name="node" default="preprocessor"/>
  <arg name="python" default="python3"/>
  <arg name="folder"/>
  <arg name="prefix"/>
  <arg name="stc_file"/>
  <arg name="stc_model_type" default="Sum"/>
  <arg name="stc_model_param" default="0"/>
  <arg name="stc_strategy_type" default="Best"/>
  <arg name="stc_strategy_param" default="100"/>
  <arg name="model" default=""/>
  <arg name="strategy" default=""/>
  <arg name="time" default="0"/>
  <arg name="gain" default="0.001"/>
  <arg name="image" default="/image"/>
  <arg name="distance" default="/distance"/>

  <node name="$(eval 'map_preprocessor' if node == 'preprocessor' else 'tempjax_navigator')"
        pkg="tempjax" type="tempjax_ros" args="$(arg node)" output="screen" required="true">
    <env name="TEMPJAX_PYTHON" value="$(arg python)"/>
    <param name="folder" value="$(arg folder)"/>
    <param name="prefix" value="$(arg prefix)"/>
    <param name="stc_file" value="$(arg stc_file)"/>
    <param name="stc_model_type" value="$(arg stc_model_type)"/>
    <param name="stc_model_param" value="$(arg stc_model_param)"/>
    <param name="stc_strategy_type" value="$(arg stc_strategy_type)"/>
    <param name="stc_strategy_param" value="$(arg stc_strategy_param)"/>
    <param name="model" value="$(arg model)"/>
    <param name="strategy" value="$(arg strategy)"/>
    <param name="time" value="$(arg time)"/>
    <param name="gain" value="$(arg gain)"/>
    <remap from="/image" to="$(arg image)"/>
    <remap from="/distance" to="$(arg distance)"/>
  </node>
</launch>
